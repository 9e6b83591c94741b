"""What computes a run: the precision sac.precision resolves to, the refusal of a bf16 the machine lacks, and
the record of a run's sessions (dqpipe.learn.compute)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

import dqpipe.learn.compute as compute
from dqpipe.compute_record import merge
from dqpipe.config import load_params
from dqpipe.errors import ConfigError
from dqpipe.learn.agent import make_agent
from dqpipe.learn.compute import describe, resolve_precision

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(params=[True, False], ids=["native-bf16", "no-bf16"])
def native_bf16(request, monkeypatch):
    """Both kinds of machine on this one: whether the device computes bf16 natively (the hardware's answer)."""
    monkeypatch.setattr(compute, "bf16_supported", lambda device: request.param)
    return request.param


def test_precision_resolves_per_machine_and_bf16_is_never_quietly_fp32(native_bf16):
    assert resolve_precision("auto", "cpu") == ("bf16" if native_bf16 else "fp32")
    assert resolve_precision("fp32", "cpu") == "fp32"
    if native_bf16:
        assert resolve_precision("bf16", "cpu") == "bf16"
    else:
        with pytest.raises(ConfigError, match="sac.precision=bf16 but this machine's cpu has no native bf16.*sac.precision=fp32"):
            resolve_precision("bf16", "cpu")


def test_agent_refuses_bf16_where_the_machine_has_none(monkeypatch):
    """Regression: ``sac.precision: bf16`` on a CPU without native bf16 trained in fp32 and said nothing."""
    from point_env import PointReachEnv

    monkeypatch.setattr(compute, "bf16_supported", lambda device: False)
    sac = dataclasses.replace(load_params(ROOT / "params.yaml").sac, device="cpu", precision="bf16", buffer_size=100)
    with pytest.raises(ConfigError, match="no native bf16"):
        make_agent(PointReachEnv(), sac, 0)
    assert not make_agent(PointReachEnv(), dataclasses.replace(sac, precision="auto"), 0).policy.bf16


def test_describe_names_the_machine_and_the_resolved_precision(native_bf16):
    sac = dataclasses.replace(load_params(ROOT / "params.yaml").sac, device="cpu", torch_threads=3)
    record = describe(sac)
    assert record["device"] == "cpu" and record["precision"] == ("bf16" if native_bf16 else "fp32")
    assert record["torch_threads"] == 3 and record["processor"] and record["cpus"] >= 1 and record["torch"]
    assert "pybullet" not in record  # the packages are a record of their own: a numpy bump is no other machine


def test_package_versions_are_the_installed_ones_and_name_a_missing_package_instead_of_failing():
    """No stage depends on these packages' versions, so the training summaries and eval.json name them."""
    from importlib import metadata

    import gymnasium
    import numpy
    import stable_baselines3
    from dqpipe.compute_record import package_changes, package_versions
    assert package_versions() == {"pybullet": metadata.version("pybullet"), "stable_baselines3": stable_baselines3.__version__,
                                  "gymnasium": gymnasium.__version__, "numpy": numpy.__version__}
    assert package_versions(("numpy", "no-such-package-dqpipe")) == {
        "numpy": numpy.__version__, "no_such_package_dqpipe": "not installed"}
    assert package_changes({"numpy": "1.0", "pybullet": "3.2"}, {"numpy": "2.0", "pybullet": "3.2", "gymnasium": "1.1"}) == [
        "numpy 1.0 → 2.0", "gymnasium not recorded → 1.1"]
    assert package_changes({"numpy": "1.0"}, {"numpy": "1.0"}) == []


records = st.lists(st.fixed_dictionaries({"precision": st.sampled_from(["bf16", "fp32"]), "cpus": st.integers(1, 4)}),
                   min_size=1, max_size=4)


@given(records)
def test_merge_keeps_agreeing_values_and_joins_the_rest(sessions):
    merged = merge(sessions)
    for key in ("precision", "cpus"):
        distinct = list(dict.fromkeys(str(s[key]) for s in sessions))
        assert merged[key] == (sessions[0][key] if len(distinct) == 1 else " | ".join(distinct))
    assert merge([{"precision": "bf16"}, {"precision": "bf16", "gpu": "H100"}]) == {"precision": "bf16", "gpu": "unknown | H100"}


@pytest.mark.skipif(__import__("torch").cuda.is_available(), reason="this machine has CUDA: sac.device=cuda is met")
def test_sac_device_cuda_without_cuda_is_refused_not_quietly_the_cpu():
    """Regression: SB3's get_device("cuda") falls back to the CPU without a word, so a run asked for on the GPU
    trained on the CPU (days at the paper's budget) and recorded device cpu."""
    sac = dataclasses.replace(load_params(ROOT / "params.yaml").sac, device="cuda")
    with pytest.raises(ConfigError, match="sac.device=cuda but torch .* sees no CUDA device: set sac.device=auto"):
        describe(sac)
    assert compute.resolve_device("auto").type == "cpu" and compute.resolve_device("cpu").type == "cpu"
    assert compute.main(["fp32", "cuda"]) == 2


def test_a_session_is_added_where_it_differs_from_the_last_and_the_last_is_returned():
    from dqpipe.compute_record import add_session
    records: list[dict] = []
    assert add_session(records, {"cpu": "A"}) is None and records == [{"cpu": "A"}]  # the first session
    assert add_session(records, {"cpu": "A"}) is None and records == [{"cpu": "A"}]  # the same again
    assert add_session(records, {"cpu": "B"}) == {"cpu": "A"}
    assert add_session(records, {"cpu": "A"}) == {"cpu": "B"} and records == [{"cpu": "A"}, {"cpu": "B"}, {"cpu": "A"}]
