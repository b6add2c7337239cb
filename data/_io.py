"""Atomic writes of D4RL-layout HDF5 files, shared by every recipe in data/.

A dataset is written to a temporary file beside its destination and moved into
place with os.replace, so a kill during a write never leaves a half-written
file under the final name. A writer killed with kill -9 does leave its
temporary file, <path>.tmp-<PID>; remove_stale_tmp(path), called at the start
of every such write, deletes those whose process is gone.

write_atomic does the same for any other file: qdc.py's checkpoints, logs and summaries, the
behaviour-policy trainers' weights and curves. This module imports no torch.
"""

from __future__ import annotations

import errno
import io
import os
import re

import h5py
import numpy as np

D4RL_KEYS = ("observations", "actions", "rewards", "terminals", "timeouts")


def _pid_dead(pid: int) -> bool:
    """True only when no process `pid` exists (a process of another user counts as alive)."""
    if pid <= 0:  # 0 / negative address process groups, not a writer
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except (PermissionError, OverflowError):  # another user's process; a number too big to be a PID
        return False
    return False


def remove_stale_tmp(path: str) -> list[str]:
    """Delete `<path>.tmp-<PID>` files whose PID is not a live process; return the paths removed.

    Only that exact pattern in path's folder is touched: a suffix that is not
    a decimal integer, a live PID (ours included) or a non-file is left alone.
    Best effort: a file that cannot be removed is skipped, not an error. PIDs
    are this machine's: do not share the folder with writers on other hosts.
    """
    folder = os.path.dirname(path)
    prefix = os.path.basename(path) + ".tmp-"
    try:
        names = os.listdir(folder or ".")
    except OSError:  # no folder yet: nothing to clean
        return []
    removed = []
    for name in sorted(names):
        suffix = name[len(prefix) :]
        if not name.startswith(prefix) or not re.fullmatch(r"[0-9]+", suffix):
            continue
        tmp = os.path.join(folder, name)
        if not _pid_dead(int(suffix)) or not os.path.isfile(tmp):
            continue
        try:
            os.remove(tmp)
        except OSError:  # gone already (another cleaner) or not ours to remove
            continue
        removed.append(tmp)
    return removed


def write_atomic(path: str, content: bytes | str) -> str:
    """Write `content` to a temporary file beside `path`, then move it into place; returns `path`."""
    remove_stale_tmp(path)
    tmp = f"{path}.tmp-{os.getpid()}"
    try:
        with open(tmp, "wb") as f:
            f.write(content.encode() if isinstance(content, str) else content)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as e:
        # a full disk, a read-only or vanished folder: the old file stays as it was, no
        # temporary copy is left beside it, and the error names the file it was writing
        remove_quietly(tmp)
        raise named(e, path) from None
    except BaseException:
        remove_quietly(tmp)
        raise
    return path


def named(e: Exception, path: str) -> OSError:
    """e as an OSError that names `path` (a failed write() names no file) and the fix to try.
    h5py reports a failed write as a RuntimeError whose text holds the errno."""
    code = getattr(e, "errno", None)
    what = getattr(e, "strerror", None) or " ".join(str(e).split())
    found = re.search(r"errno = (\d+)", what)
    if code is None and found:
        code = int(found.group(1))
        what = os.strerror(code)
    if code == errno.ENOSPC:
        what += " (free some space, then continue the run with scripts/durable.py --resume)"
    return OSError(code, f"cannot write: {what}", path)


def remove_quietly(path: str):
    """Remove `path` if it is there; a folder that vanished or turned read-only leaves it be."""
    try:
        os.remove(path)
    except OSError:
        pass


def append_line(path: str, text: str) -> str:
    """Append `text` to the existing file `path` in one write; a write that fails (a full disk)
    is cut back off, so the file holds whole lines only. A missing file is an error (it was
    removed under its writer), not created anew."""
    try:
        fd = os.open(path, os.O_WRONLY | os.O_APPEND)
    except FileNotFoundError:
        raise FileNotFoundError(errno.ENOENT, "was removed while the run wrote it", path) from None
    except OSError as e:  # a read-only folder
        raise named(e, path) from None
    try:
        size = os.fstat(fd).st_size
        content = text.encode()
        try:
            if os.write(fd, content) != len(content):
                raise OSError(errno.ENOSPC, "No space left on device (a partial write)", path)
        except OSError as e:
            os.ftruncate(fd, size)
            raise named(e, path) from None
    finally:
        os.close(fd)
    return path


def open_h5(path: str, bad) -> h5py.File:
    """Open an HDF5 file for reading; bad(problem) builds the error for a file that is not one."""
    if not h5py.is_hdf5(path):
        raise bad(
            "not an HDF5 file (a partial download or copy, or an error page saved as the file?)"
        )
    try:
        return h5py.File(path, "r")
    except OSError as e:
        raise bad(f"not a readable HDF5 file ({' '.join(str(e).split())})") from None


def write_d4rl(path: str, arrays: dict, attrs: dict | None = None) -> str:
    """Write `arrays` (D4RL keys, optional "infos/..." and "metadata/..." keys) to `path` atomically.

    `attrs` become root attributes (e.g. source, recipe, seed, ref_min_score,
    ref_max_score). Returns `path`.
    """
    missing = [k for k in D4RL_KEYS if k not in arrays]
    if missing:
        raise ValueError(f"write_d4rl: missing keys {missing}; a D4RL file needs {list(D4RL_KEYS)}")
    n = len(arrays["observations"])
    for k in D4RL_KEYS:
        if len(arrays[k]) != n:
            raise ValueError(f"write_d4rl: '{k}' has {len(arrays[k])} rows, observations has {n}")
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    # the file is built in memory and written by write_atomic: a full disk then fails one plain
    # write (h5py failing mid-file leaves objects it cannot release, and the interpreter crashes
    # at exit), and the old file, if any, stays as it was
    buffer = io.BytesIO()
    with h5py.File(buffer, "w") as f:
        for k, v in arrays.items():
            v = np.asarray(v)
            if k in ("terminals", "timeouts"):
                v = v.astype(bool)
            elif v.dtype == np.float64:
                v = v.astype(np.float32)
            f.create_dataset(k, data=v)
        for k, v in (attrs or {}).items():
            f.attrs[k] = v
    return write_atomic(path, buffer.getvalue())


def import_robotics():
    """gymnasium_robotics, imported without the notice it prints to stderr on import about the Adroit
    v1 envs' rewards (gymnasium-robotics PR 220): it printed on every run, Maze2D and hopper included.
    Only that one notice is dropped; any other stays."""
    try:
        from farama_notifications import notifications

        for version, text in list(notifications.get("gymnasium_robotics", {}).items()):
            if "Adroit" in text and "reward functions were updated" in text:
                del notifications["gymnasium_robotics"][version]
    except ImportError:
        pass
    import gymnasium_robotics

    return gymnasium_robotics
