import pytest
import torch

from torchconic import cpu_kernel
from torchconic.backend import torch_only

_DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


@pytest.fixture(params=_DEVICES)
def device(request):
    """Every available device: cpu, plus cuda when present."""
    return torch.device(request.param)


@pytest.fixture(params=[torch.float32, torch.float64], ids=["float32", "float64"])
def dtype(request):
    """Both floating dtypes the library supports."""
    return request.param


@pytest.fixture(params=["torch", "kernel"])
def backend(request):
    """Both implementations: the torch path (CUDA's and autograd's) and the compiled CPU kernel.

    Modules whose tests must hold on both use ``pytestmark = pytest.mark.usefixtures("backend")``;
    the kernel runs are skipped where there is no C compiler (or ``TORCHCONIC_CPU_KERNEL=0``).
    """
    if request.param == "torch":
        with torch_only():
            yield "torch"
    elif not cpu_kernel.available():
        pytest.skip("the C kernel is not available (no compiler, or TORCHCONIC_CPU_KERNEL=0)")
    else:
        yield "kernel"
