"""Which runs may be averaged together: runs grouped by their configuration, all params but the reward and
the seed (``sac.precision`` as the run resolved it, where recorded), and by the code revision they ran where it
is known.

The aggregate report compares the rewards within a configuration, over its seeds. Averaging runs whose other
params differ (the paper's Eq. 9 and the learning configuration, say, or two learning rates), or whose code
differs, would blend two experiments into one row, so every group is one configuration of one code revision,
named by what sets it apart from the others.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping, Sequence

from dqpipe.report.inputs import RunMetrics

COMPARED_KEYS = ("reward", "seed")
"""The params a group's runs may differ in: the comparison and its repetitions."""
IGNORED_PREFIXES = ("assets.", "sac.torch_threads", "sac.device", "workers", "evaluate.workers")
"""Params that say where inputs come from or how many threads and processes compute: never what is learned
(``evaluate.workers``: where older runs' params had the worker count)."""


def flatten_params(params: Mapping, prefix: str = "") -> dict[str, object]:
    """``{"sac": {"gamma": 0.99}}`` → ``{"sac.gamma": 0.99}`` (lists stay values)."""
    flat: dict[str, object] = {}
    for key, value in params.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            flat.update(flatten_params(value, f"{name}."))
        else:
            flat[name] = value
    return flat


def configuration(params: Mapping) -> dict[str, object]:
    """The params that define a run's configuration: all but :data:`COMPARED_KEYS` and :data:`IGNORED_PREFIXES`."""
    return {k: v for k, v in flatten_params(params).items()
            if k not in COMPARED_KEYS and not k.startswith(IGNORED_PREFIXES)}


@dataclasses.dataclass(frozen=True)
class ConfigurationGroup:
    """Runs of one configuration (any rewards and seeds).

    ``differences`` holds the params whose values set this group apart from the other groups given with it
    (empty when there is one group); ``label`` names the group by its reward form and those params.
    """

    label: str
    reward_form: str
    differences: Mapping[str, object]
    runs: tuple[RunMetrics, ...]


def _value(value: object) -> str:
    return json.dumps(value, sort_keys=True) if not isinstance(value, str) else value


def group_runs(runs: Sequence[RunMetrics]) -> list[ConfigurationGroup]:
    """Runs grouped by :func:`configuration` of their params (runs without params: by reward form alone) and
    their code revision where known (runs of unknown revision group together), in order of first appearance. Each group is labelled by its reward form plus, where two groups share a form,
    the params that tell them apart."""
    keyed: dict[str, list[RunMetrics]] = {}
    configs: dict[str, dict] = {}
    for run in runs:
        config = configuration(run.params) if run.params else {}
        config["reward_form"] = run.reward_form
        if run.compute and "precision" in run.compute:
            # What the encoder computed in (auto resolves per machine), so bf16 and fp32 runs are never averaged.
            config["sac.precision"] = run.compute["precision"]
        if run.revision:
            config["code revision"] = run.revision[:10]
        key = json.dumps(config, sort_keys=True, default=str)
        keyed.setdefault(key, []).append(run)
        configs[key] = config
    all_keys = sorted({k for c in configs.values() for k in c})
    varying = [k for k in all_keys if len({_value(c.get(k)) for c in configs.values()}) > 1]
    groups = []
    for key, members in keyed.items():
        config = configs[key]
        same_form = [c for c in configs.values() if c["reward_form"] == config["reward_form"]]
        # Within a reward form, the params that tell its groups apart.
        extra = [f"{k}={_value(config.get(k))}" for k in varying
                 if k != "reward_form" and len({_value(c.get(k)) for c in same_form}) > 1]
        label = f"{config['reward_form']} ({', '.join(extra)})" if extra else config["reward_form"]
        groups.append(ConfigurationGroup(label, config["reward_form"], {k: config.get(k) for k in varying}, tuple(members)))
    return groups
