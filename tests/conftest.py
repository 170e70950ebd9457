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
