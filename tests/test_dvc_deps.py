"""DVC re-runs a stage only when its inputs change: every stage depends on all the package code it can run,
and byte-compiled files are not inputs."""

import ast
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "src" / "dqpipe"


def module_path(name: str) -> Path | None:
    """The source file of a ``dqpipe`` module (a package's ``__init__.py``), or None if it is not ours."""
    if name != "dqpipe" and not name.startswith("dqpipe."):
        return None
    parts = name.split(".")[1:]
    if not parts:
        return PACKAGE / "__init__.py"
    relative = Path(*parts)
    for candidate in (PACKAGE / relative.with_suffix(".py"), PACKAGE / relative / "__init__.py"):
        if candidate.exists():
            return candidate
    return None


def imported_modules(path: Path) -> set[str]:
    """Every module an ``import`` or ``from ... import`` anywhere in the file names (function-local ones
    included), with ``from package import module`` resolved to the module where it is one."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
            names.update(f"{node.module}.{alias.name}" for alias in node.names)
    return names


def import_closure(script: Path) -> set[Path]:
    """The dqpipe source files a stage script can run: its imports, theirs, and every parent package."""
    seen: set[Path] = set()
    queue = [script]
    while queue:
        for name in imported_modules(queue.pop()):
            parts = name.split(".")
            for depth in range(1, len(parts) + 1):
                path = module_path(".".join(parts[:depth]))
                if path is not None and path not in seen:
                    seen.add(path)
                    queue.append(path)
    return seen


def covered(path: Path, deps: list[str]) -> bool:
    relative = path.relative_to(ROOT).as_posix()
    return any(relative == dep or relative.startswith(dep.rstrip("/") + "/") for dep in deps)


def test_every_stage_depends_on_all_the_code_it_can_run():
    stages = yaml.safe_load((ROOT / "dvc.yaml").read_text())["stages"]
    missing = []
    for name, stage in stages.items():
        deps = [d if isinstance(d, str) else next(iter(d)) for d in stage.get("deps", [])]
        script = ROOT / "stages" / f"{name}.py"
        assert f"stages/{name}.py" in deps, f"{name}: its script is not a dep"
        for path in sorted(import_closure(script)):
            if path.name == "__init__.py" and not path.read_text().strip():
                continue  # an empty package marker runs nothing
            if not covered(path, deps):
                missing.append(f"{name}: {path.relative_to(ROOT)}")
            for data in package_data_read(path):
                if not covered(data, deps):
                    missing.append(f"{name}: {data.relative_to(ROOT)} (read by {path.name})")
    assert not missing, "stages missing deps on code they run:\n" + "\n".join(missing)


def package_data_read(path: Path) -> set[Path]:
    """The package's data files (its files that are not Python) whose name a module holds as a string: the files
    it reads with ``importlib.resources`` or beside itself. Regression: convert writes each object's mass from
    ``assets/ycb_objects.csv`` but did not depend on it."""
    data = {p for p in PACKAGE.rglob("*") if p.is_file() and p.suffix not in (".py", ".pyc")}
    strings = {node.value for node in ast.walk(ast.parse(path.read_text()))
               if isinstance(node, ast.Constant) and isinstance(node.value, str)}
    return {p for p in data if p.name in strings}


def test_editing_the_report_retrains_nothing():
    stages = yaml.safe_load((ROOT / "dvc.yaml").read_text())["stages"]
    for name in ("pretrain", "finetune", "evaluate"):
        deps = [d if isinstance(d, str) else next(iter(d)) for d in stages[name]["deps"]]
        for module in (PACKAGE / "report").glob("*.py"):
            assert not covered(module, deps), (name, module.name)


def test_no_stage_depends_on_the_worker_count():
    """``workers`` (how many processes run the evaluation's episodes and the posed scenes) changes no result, so no
    stage lists it, and a stage that lists a whole section cannot reach it (it is a top-level key). The evaluate
    stage depends on the whole evaluate section (.ci/shortened-pipeline checks ``dvc status`` after a change of
    ``workers``, for real)."""
    stages = yaml.safe_load((ROOT / "dvc.yaml").read_text())["stages"]
    for name, stage in stages.items():
        listed = [entry for entry in stage.get("params", []) if isinstance(entry, str)]
        assert not any(entry == "workers" or entry.startswith("workers.") for entry in listed), name
    assert "evaluate" in stages["evaluate"]["params"]


def test_bytecode_is_not_an_input():
    patterns = (ROOT / ".dvcignore").read_text().split()
    assert "__pycache__/" in patterns and "*.pyc" in patterns


def test_the_closure_sees_function_local_imports(tmp_path):
    script = tmp_path / "stage.py"
    script.write_text("def main():\n    from dqpipe.evaluate import evaluate_agent\n")
    closure = {p.relative_to(PACKAGE).as_posix() for p in import_closure(script)}
    assert {"evaluate.py", "stats.py", "manipulation.py", "env.py", "learn/agent.py"} <= closure


def _entries(stage: dict, *sections: str) -> list[str]:
    out = []
    for section in sections:
        for entry in stage.get(section, []):
            out.append(entry if isinstance(entry, str) else next(iter(entry)))
    return out


def test_stage_paths_come_from_the_dvc_yaml_cmd():
    """Each stage script's paths are passed by dvc.yaml's cmd (one place), and each is a declared dep or out."""
    import importlib.util
    import shlex

    stages = yaml.safe_load((ROOT / "dvc.yaml").read_text())["stages"]
    for name, stage in stages.items():
        spec = importlib.util.spec_from_file_location(f"stage_{name}", ROOT / "stages" / f"{name}.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        words = shlex.split(stage["cmd"])
        given = dict(zip(words[2::2], words[3::2]))
        assert set(given) == {f"--{key.replace('_', '-')}" for key in module.PATHS}, name
        declared = _entries(stage, "deps", "outs", "metrics", "plots")
        for option, path in given.items():
            if path == "dvc.lock":
                continue  # the report's provenance: DVC's own file, not a dep
            assert any(path == d or d.startswith(path.rstrip("/") + "/") or path.startswith(d.rstrip("/") + "/")
                       for d in declared), f"{name}: {option} {path} is neither a dep nor an out"


def params_read(path: Path) -> set[str]:
    """The top-level params.yaml sections a file reads as ``params.<section>`` or ``self.params.<section>``."""
    import dataclasses

    from dqpipe.config import Params

    sections = {field.name for field in dataclasses.fields(Params)}
    read = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Attribute) and node.attr in sections:
            owner = node.value
            if (isinstance(owner, ast.Name) and owner.id == "params") or (
                    isinstance(owner, ast.Attribute) and owner.attr == "params"):
                read.add(node.attr)
    return read


# Sections that a module in a stage's import closure reads but the stage never uses: (stage, section) -> why.
# The check works per module, so it cannot tell a branch the stage never takes. config.py is not scanned: it
# validates the whole file, whichever stage loads it. ``workers`` changes no result (above).
READ_BUT_UNUSED = {
    ("scene", "reward"): "the scene checks build an env only to render it: they take no step, so earn no reward",
    ("scene", "reward_form"): "as reward",
    ("scene", "reward_params"): "as reward",
    ("scene", "objects"): "its env is given assets.objects; ReachEnv falls back on objects.train only without ids",
    ("pretrain", "finetune"): "dqpipe.learn.train reads it only for the finetune stage",
    ("finetune", "pretrain"): "dqpipe.learn.train reads it only for the pretrain stage",
}


def test_every_stage_declares_the_params_its_code_reads():
    """A param that a stage's code reads but its ``params:`` leaves out changes nothing for DVC: ``dvc exp run -S``
    of it re-runs nothing and reports the old results under the new value. Regression: no stage declared
    ``reward_form``, so ``-S reward_form=progress`` alone trained nothing."""
    stages = yaml.safe_load((ROOT / "dvc.yaml").read_text())["stages"]
    missing = []
    for name, stage in stages.items():
        script = ROOT / "stages" / f"{name}.py"
        read = set().union(*(params_read(path) for path in import_closure(script) | {script} if path.name != "config.py"))
        declared = {entry.split(".")[0] for entry in stage.get("params", []) if isinstance(entry, str)}
        missing += [f"{name}: {section}" for section in sorted(read - declared - {"workers"})
                    if (name, section) not in READ_BUT_UNUSED]
    assert not missing, "stages reading params they do not declare:\n" + "\n".join(missing)


def test_a_training_stage_declares_exactly_the_params_its_fingerprint_hashes():
    """One list, ``dqpipe.learn.train.training_params``, says what shapes a training run: DVC re-runs the stage and
    an unfinished run starts again (its fingerprint) on the same changes, never one without the other."""
    from dqpipe.learn.train import training_params

    stages = yaml.safe_load((ROOT / "dvc.yaml").read_text())["stages"]
    for name in ("pretrain", "finetune"):
        declared = [entry for entry in stages[name]["params"] if isinstance(entry, str)]
        assert sorted(declared) == sorted(training_params(name)), name


def test_the_params_check_sees_a_read_through_self(tmp_path):
    source = tmp_path / "module.py"
    source.write_text("def f(self, params):\n    return self.params.reward_form, params.sac.gamma, other.seed\n")
    assert params_read(source) == {"reward_form", "sac"}


def test_no_stage_output_that_no_cache_can_restore_is_deleted_before_its_stage_runs():
    """DVC deletes a stage's outputs before its command runs, unless ``persist``; one with ``cache: false`` is in no
    cache that ``dvc checkout`` could restore. Regression: ``evaluate.episodes: 0`` then ``dvc repro`` printed one
    line, and metrics/eval.json, eval_episodes.csv and eval_per_object.json were gone for good. Each stage replaces
    its files whole when it ends (dqpipe.io), so keeping them until then is safe."""
    stages = yaml.safe_load((ROOT / "dvc.yaml").read_text())["stages"]
    lost = [f"{name}: {path}" for name, stage in stages.items() for section in ("outs", "metrics", "plots")
            for entry in stage.get(section, []) if isinstance(entry, dict)
            for path, flags in entry.items() if flags.get("cache") is False and not flags.get("persist")]
    assert not lost, "uncached outputs DVC would delete before the stage runs:\n" + "\n".join(lost)


def test_every_plot_names_columns_its_file_has():
    """Regression: validation.csv's plots named no y, so DVC drew its last column (success_pose, mostly 0), and
    eval_episodes.csv was drawn as one line through five policies' rows. Each plot names its x and y, and they are
    columns the pipeline's output check (dqpipe.outputs.CSV_COLUMNS) requires of the file."""
    from dqpipe.outputs import CSV_COLUMNS

    spec = yaml.safe_load((ROOT / "dvc.yaml").read_text())
    plots = [(path, flags["x"], flags.get("y")) for stage in spec["stages"].values() for entry in stage.get("plots", [])
             for path, flags in entry.items()]
    for definition in spec.get("plots", []):
        [(_, flags)] = definition.items()
        plots += [(path, flags["x"], column) for path, column in flags["y"].items()]
    assert plots
    for path, x, y in plots:
        assert y is not None, f"{path}: no y"
        assert {x, y} <= set(CSV_COLUMNS[path]), f"{path}: {x}, {y} not in {CSV_COLUMNS[path]}"
