import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")


import pytest  # noqa: E402


@pytest.fixture
def one_torch_thread():
    """Run a test with one torch thread: on a shared 2-core CPU one thread beats two contended ones."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="session")
def mini_endomotion(tmp_path_factory):
    """The one mini EndoMotion of the suite (expert rollouts of 2 procedures, 36 frames each, 64 px,
    LeRobotDataset v3), built once per session (per xdist worker): its root folder."""
    from endowam_fixtures import mini_endomotion_root

    return mini_endomotion_root(tmp_path_factory, 64)
