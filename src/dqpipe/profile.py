"""Run profiles: the shortened CI pipeline is the full pipeline with only params changed.

A profile (``profiles/<name>.yaml``) is a nested mapping of overrides. Every key it names
must already exist in ``params.yaml``: a profile can change values, never add settings or
code paths. ``python -m dqpipe.profile ci`` merges the overrides into ``params.yaml`` in
place (comments kept), checks the result with :func:`dqpipe.config.params_from_dict`, and
then ``dvc repro`` runs the very same stages. ``git checkout params.yaml`` undoes it.
"""

from __future__ import annotations

import argparse
import io
from pathlib import Path

import yaml
from ruamel.yaml import YAML

from dqpipe.cli import exit_status
from dqpipe.config import Params, params_from_dict
from dqpipe.errors import ConfigError
from dqpipe.io import write_text_atomic


def merge_overrides(base: dict, overrides: dict, where: str = "") -> None:
    """Recursively write ``overrides`` into ``base`` in place; unknown keys raise ConfigError."""
    for key, value in overrides.items():
        path = f"{where}.{key}" if where else str(key)
        if key not in base:
            raise ConfigError(f"profile key {path} is not in params.yaml: a profile may only change existing params")
        if isinstance(value, dict):
            if not isinstance(base[key], dict):
                raise ConfigError(f"profile key {path} is a mapping but params.yaml has a value there")
            merge_overrides(base[key], value, path)
        else:
            base[key] = value


def parse_assignment(text: str) -> dict:
    """``a.b.c=value`` (value read as YAML) as the nested mapping ``{a: {b: {c: value}}}``."""
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise ConfigError(f"--set {text!r} is not KEY=VALUE: write it as, e.g., --set reward=euler")
    nested: dict = {}
    node = nested
    *parents, leaf = key.split(".")
    for part in parents:
        node = node.setdefault(part, {})
    node[leaf] = yaml.safe_load(value)
    return nested


def apply_profile(profile_path: Path | None | list[Path], params_path: Path, assignments: list[str] = ()) -> None:
    """Merge profiles' overrides (in order; one path, a list, or None), then ``KEY=VALUE`` assignments,
    into ``params_path``. Written atomically, comments preserved, and only if the merged params are valid.
    """
    paths = [] if profile_path is None else [profile_path] if isinstance(profile_path, Path) else list(profile_path)
    profiles = []
    for path in paths:
        if not path.exists():
            names = ", ".join(sorted(p.stem for p in path.parent.glob("*.yaml"))) or "none"
            raise ConfigError(f"profile {path} not found: available profiles are {names}")
        profiles.append(yaml.safe_load(path.read_text()) or {})
    round_trip = YAML()
    round_trip.preserve_quotes = True
    round_trip.indent(mapping=2, sequence=4, offset=2)
    document = round_trip.load(params_path.read_text())
    for overrides in profiles:
        merge_overrides(document, overrides)
    for assignment in assignments:
        merge_overrides(document, parse_assignment(assignment))
    buffer = io.StringIO()
    round_trip.dump(document, buffer)
    text = buffer.getvalue()
    params_from_dict(yaml.safe_load(text))  # the merged params must still be valid
    write_text_atomic(params_path, text)


def params_with(params_path: Path, assignments: list[str] = ()) -> Params:
    """``params_path``'s params with ``KEY=VALUE`` assignments applied, validated, the file left untouched
    (for benchmarks that try a param without editing params.yaml)."""
    document = yaml.safe_load(params_path.read_text()) or {}
    for assignment in assignments:
        merge_overrides(document, parse_assignment(assignment))
    return params_from_dict(document)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Apply a run profile (profiles/NAME.yaml) and/or KEY=VALUE assignments to params.yaml in place.")
    parser.add_argument("names", nargs="*", help="profile names, applied in order, e.g. short learn (none: only the --set assignments)")
    parser.add_argument("--profiles", default="profiles", type=Path)
    parser.add_argument("--params", default="params.yaml", type=Path)
    parser.add_argument("--set", action="extend", nargs="+", default=[], metavar="KEY=VALUE",
                        help="overrides, e.g. --set seed=2 reward=euler (or one --set each)")
    args = parser.parse_args(argv)

    def apply() -> None:
        apply_profile([args.profiles / f"{name}.yaml" for name in args.names], args.params, args.set)
        what = f"profile {' + '.join(args.names)}" if args.names else "the assignments"
        print(f"applied {what} to {args.params} (undo: git checkout {args.params})")

    return exit_status(apply)


if __name__ == "__main__":
    raise SystemExit(main())
