import numpy as np
import pytest
import torch

from stages.common.device import resolve_device, seed_everything
from stages.common.errors import DpsrInputError


def test_resolve_device():
    assert resolve_device("cpu") == "cpu"
    assert resolve_device("auto") == ("cuda" if torch.cuda.is_available() else "cpu")
    with pytest.raises(DpsrInputError, match="--device must be one of"):
        resolve_device("tpu")
    if not torch.cuda.is_available():
        with pytest.raises(DpsrInputError, match="no CUDA device"):
            resolve_device("cuda")


def test_seed_everything_is_reproducible():
    a = (seed_everything(7).random(3), torch.rand(3), np.random.rand())
    b = (seed_everything(7).random(3), torch.rand(3), np.random.rand())
    assert np.allclose(a[0], b[0]) and torch.equal(a[1], b[1]) and a[2] == b[2]
