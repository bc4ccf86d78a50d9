"""``describe.device``: auto, cpu or cuda, and never the CPU where a GPU was asked for."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from gmld_logs.errors import ConfigError
from gmld_logs.model.describer import GmldDescriber, resolve_device
from gmld_logs.stages.describe_workers import DescriberSpec, DescribeWorkers


def test_auto_is_cuda_where_torch_sees_one_else_the_cpu() -> None:
    assert resolve_device("auto") == ("cuda" if torch.cuda.is_available() else "cpu")
    assert resolve_device("cpu") == "cpu"


@pytest.mark.parametrize("device", ["gpu", "tpu", "cuda:x", ""])
def test_unknown_devices_are_config_errors(device: str) -> None:
    with pytest.raises(ConfigError, match="choose auto, cpu, cuda"):
        resolve_device(device)


def test_cuda_without_a_gpu_is_a_one_line_error() -> None:
    if torch.cuda.is_available():
        pytest.skip("this machine has a CUDA device")
    for device in ("cuda", "cuda:0"):
        with pytest.raises(ConfigError, match="sees no CUDA device") as err:
            GmldDescriber(device=device)
        assert "\n" not in str(err.value)


def test_auto_describes_on_the_resolved_device() -> None:
    describer = GmldDescriber(device="auto", crop_radius=10.0)
    assert describer.device == torch.device(resolve_device("auto"))
    if describer.device.type != "cpu":
        pytest.skip("the CPU path only")
    rng = np.random.default_rng(0)
    cloud = np.c_[rng.uniform(-9, 9, (4000, 2)), rng.normal(0, 0.05, 4000)].astype(np.float32)
    cloud[:1000, 2] += np.repeat(np.arange(4.0), 250)  # some structure above the ground
    same = GmldDescriber(device="cpu", crop_radius=10.0).describe(cloud)
    found = describer.describe(cloud)
    np.testing.assert_array_equal(found.descriptors, same.descriptors)


def test_workers_take_auto_on_the_cpu_only() -> None:
    if torch.cuda.is_available():
        with pytest.raises(ConfigError, match="workers"):
            DescribeWorkers(DescriberSpec("gmld", None, "auto", "training"), 2)
        return
    pool = DescribeWorkers(DescriberSpec("gmld", None, "auto", "training"), 2)
    assert pool.spec.device == "cpu"  # what the worker processes build
