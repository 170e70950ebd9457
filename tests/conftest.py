"""Test configuration: every device test runs on the CPU backend, and on CUDA when present."""
import pytest
import warp as wp

wp.config.quiet = True
wp.init()

DEVICES = ["cpu"] + (["cuda:0"] if wp.get_cuda_device_count() > 0 else [])


@pytest.fixture(params=DEVICES)
def device(request):
    """Warp device name to run on."""
    return request.param


@pytest.fixture(scope="session")
def landed_pour():
    """The falling pour 0.25 s in (the lower layers landed, the upper ones falling onto them), per
    device: (checkpoint arrays, scalars) to restore into fresh simulators."""
    from dem_scenes import falling_pour  # tests/ is on sys.path (pytest's rootdir conftest)

    cache = {}

    def get(device):
        if device not in cache:
            land = falling_pour(device, list_margin=3e-3)
            land.run(int(0.25 / land.dt))
            cache[device] = ({k: a.numpy().copy() for k, a in land.checkpoint_arrays().items()},
                             land.checkpoint_scalars())
        return cache[device]

    return get
