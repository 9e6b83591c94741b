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
from ruamel.yaml import YAMLError as RoundTripError

from dqpipe.cli import exit_status
from dqpipe.config import Params, exponent_float, load_yaml, params_from_dict, yaml_line
from dqpipe.errors import ConfigError, DqpipeError
from dqpipe.io import write_text_atomic

SET = "--set"


def _first_leaf(path: str, value) -> str:
    """``seed`` and ``{x: {y: 1}}`` as ``seed.x.y``: the key as it was written after ``--set``."""
    while isinstance(value, dict) and value:
        key, value = next(iter(value.items()))
        path = f"{path}.{key}"
    return path


def merge_overrides(base: dict, overrides: dict, where: str = "", source: str = "profile") -> None:
    """Recursively write ``overrides`` into ``base`` in place; unknown keys and a section where params.yaml has a
    value (or the reverse) raise ConfigError. ``source``: ``--set`` or the profile's path, for the messages."""
    assignment = source == SET
    for key, value in overrides.items():
        path = f"{where}.{key}" if where else str(key)
        if assignment:
            label = f"--set {_first_leaf(path, value)}"
        else:
            label = f"profile key {path}" if source == "profile" else f"profile {source}: key {path}"
        if key not in base:
            who = "--set" if assignment else "a profile"
            raise ConfigError(f"{label} is not in params.yaml: {who} may only change existing params")
        current = base[key]
        if isinstance(value, dict):
            if isinstance(current, list):
                fix = f"--set '{path}=[a, b]'" if assignment else f"{key}: [a, b]"
                raise ConfigError(f"{label}: {path} is a list, not a section: write {fix}")
            if not isinstance(current, dict):
                fix = f"--set {path}=VALUE" if assignment else f"{key}: VALUE"
                raise ConfigError(f"{label}: {path} is a value, not a section: write {fix}")
            merge_overrides(current, value, path, source)
        elif isinstance(current, dict):
            fix = f"--set {path}.KEY=VALUE" if assignment else f"its keys under {key}:"
            raise ConfigError(f"{label}: {path} is a section, not a value: write {fix}")
        else:
            if isinstance(current, float) and (number := exponent_float(value)) is not None:
                value = number  # `3e-4` is text to PyYAML: written as the float it means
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
    try:
        node[leaf] = yaml.safe_load(value)
    except yaml.YAMLError:
        raise ConfigError(f"--set {text}: {value!r} is not valid YAML: close its brackets and quotes, "
                          f"or quote it as text (--set {key}=\"'...'\")") from None
    return nested


def _mapping(data, what: str) -> dict:
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{what} must be a mapping of KEY: VALUE lines, got a {type(data).__name__}: "
                          "write it as, e.g., seed: 2")
    return data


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
        profiles.append((path, _mapping(load_yaml(path), f"profile {path}")))
    # The stages' own parse first: a missing file, bad YAML or a repeated key is one line naming the file.
    _mapping(load_yaml(params_path), str(params_path))
    round_trip = YAML()
    round_trip.preserve_quotes = True
    round_trip.indent(mapping=2, sequence=4, offset=2)
    try:
        # Once through the editor unchanged first: a file DVC rewrote (`dvc exp run -S`: lists indented 2) comes
        # back in this layout, where the edits below keep the text valid. (Regression: replacing a list in DVC's
        # layout lost a line break, "convert: decomposition: vhacd", and the check below failed in a traceback.)
        document = round_trip.load(_dumped(round_trip, round_trip.load(params_path.read_text())))
    except RoundTripError as exc:  # YAML 1.1 (the stages) and 1.2 (this editor) differ in a few corners
        raise ConfigError(f"{params_path}{yaml_line(exc)} is YAML 1.1 but not 1.2, which this editor keeps comments with: "
                          "fix that line") from None
    for path, overrides in profiles:
        merge_overrides(document, overrides, source=str(path))
    for assignment in assignments:
        merge_overrides(document, parse_assignment(assignment), source=SET)
    text = _dumped(round_trip, document)
    try:
        merged = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(f"the edited {params_path} would not be valid YAML{yaml_line(exc)} (the comment-keeping editor "
                          f"tripped on its layout): {params_path} is unchanged; edit the value there by hand") from None
    params_from_dict(merged)  # the merged params must still be valid
    write_text_atomic(params_path, text)


def _dumped(round_trip: YAML, document) -> str:
    buffer = io.StringIO()
    round_trip.dump(document, buffer)
    return buffer.getvalue()


def params_with(params_path: Path, assignments: list[str] = ()) -> Params:
    """``params_path``'s params with ``KEY=VALUE`` assignments applied, validated, the file left untouched
    (for benchmarks that try a param without editing params.yaml)."""
    document = _mapping(load_yaml(params_path), str(params_path))
    for assignment in assignments:
        merge_overrides(document, parse_assignment(assignment), source=SET)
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
        if not args.names and not args.set:  # a usage error (exit 2), not a silent "applied"
            raise DqpipeError("nothing to apply: name a profile (e.g. python -m dqpipe.profile ci) or give --set KEY=VALUE")
        apply_profile([args.profiles / f"{name}.yaml" for name in args.names], args.params, args.set)
        what = f"profile {' + '.join(args.names)}" if args.names else "the assignments"
        print(f"applied {what} to {args.params} (undo: git checkout {args.params})")

    return exit_status(apply)


if __name__ == "__main__":
    raise SystemExit(main())
