"""Fixtures shared by test_qdc.py, test_run.py and scripts/test_*.py."""

import pytest


@pytest.fixture(scope="session")
def tiny_maze(tmp_path_factory):
    """A 3000-step rebuilt maze2d-umaze-dense file (the real recipe, tiny size; dense rewards
    make every return a distinct real number)."""
    from data import maze2d

    path = str(tmp_path_factory.mktemp("maze") / "maze2d-umaze-dense-rebuilt.hdf5")
    maze2d.build("maze2d-umaze-dense", path, n_steps=3000, seed=0, progress=False, ref_episodes=2)
    return path
