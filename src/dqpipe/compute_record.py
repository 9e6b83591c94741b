"""The record of what computed a training run (:mod:`dqpipe.learn.compute` writes one per session into the
stage's ``summary.json``; the report reads them): plain data, so the report needs neither torch nor the learner.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from importlib import metadata

RESULT_PACKAGES = ("pybullet", "stable-baselines3", "gymnasium", "numpy")
"""The installed packages besides torch (which the compute record names) whose code computes a run's numbers: the
simulator, the learner, the env API, the arrays. No stage depends on their versions (a bump would re-run hours of
training whatever it changed), so the training summaries (``packages``) and ``eval.json`` say which ran: an upgrade
shows in ``dvc exp show`` and ``dvc metrics diff``."""


def package_versions(packages: Sequence[str] = RESULT_PACKAGES) -> dict[str, str]:
    """``{name: installed version}`` of ``packages`` (``not installed`` where absent), names with ``_`` for ``-``
    (flat keys that DVC's metrics show as they are). Read from the installed metadata: nothing is imported."""
    versions = {}
    for name in packages:
        try:
            versions[name.replace("-", "_")] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name.replace("-", "_")] = "not installed"
    return versions


def add_session(records: list[dict], record: dict) -> dict | None:
    """Append this session's ``record`` to a run's ``records`` (in session order) where it differs from the last
    session's; return that last record where it differed (a resume onto other machines or packages: sessions on A,
    B, then A again differ at the last resume), else None (the first session, or the same as the last)."""
    last = records[-1] if records else None
    if last != record:
        records.append(record)
    return last if last is not None and last != record else None


def merge(records: Sequence[Mapping]) -> dict:
    """One record for the sessions of a run (a resume may land on another machine): each field's value where
    the sessions agree, else their distinct values joined by `` | `` (flat, so DVC's metrics show it)."""
    merged: dict = {}
    for key in dict.fromkeys(k for r in records for k in r):
        values = list(dict.fromkeys(str(r[key]) if key in r else "unknown" for r in records))
        merged[key] = records[0][key] if len(values) == 1 else " | ".join(values)
    return merged


def label(record: Mapping | None) -> str:
    """A record in a table cell: ``cpu bf16, <processor>, N torch threads`` (``not recorded`` for None)."""
    if not record:
        return "not recorded"
    threads = record.get("torch_threads", "?")
    return (f"{record.get('device', '?')} {record.get('precision', '?')}, {record.get('processor', '?')}, "
            f"{threads} torch thread{'' if threads == 1 else 's'}")


def package_changes(before: Mapping, now: Mapping) -> list[str]:
    """``name before → now`` for each package whose version differs between two :func:`package_versions` records
    (a package one of them lacks counts as ``not recorded``), in ``now``'s order then ``before``'s."""
    names = dict.fromkeys([*now, *before])
    return [f"{name} {before.get(name, 'not recorded')} → {now.get(name, 'not recorded')}"
            for name in names if before.get(name) != now.get(name)]
