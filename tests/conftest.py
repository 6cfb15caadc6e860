import os

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")


def pytest_runtest_setup(item):
    # @pytest.mark.cuda tests (and pytest.param(..., marks=pytest.mark.cuda) cases) need a GPU.
    if item.get_closest_marker("cuda") is not None:
        import torch

        if not torch.cuda.is_available():
            pytest.skip("CUDA is not available (torch.cuda.is_available() is False)")


@pytest.fixture
def float64_rms_norm(monkeypatch):
    """TorchRL's DreamerV3 RMSNorm in the input's dtype (it computes in float32 even for float64 modules).

    For float32 inputs it is the same function; float64 comparisons of two evaluation orders can then be tight.
    """
    import torch.nn.functional as F
    import torchrl.modules.models.model_based as model_based

    def rms_norm(value, weight, eps):
        return F.rms_norm(value, (weight.shape[0],), weight.to(value.dtype), eps)

    monkeypatch.setattr(model_based, "_dreamer_v3_rms_norm", rms_norm)
