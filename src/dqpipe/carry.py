"""Carry an unfinished run of a grid to another machine or checkout through git.

A grid run (``scripts/clone-run``) lives in its clone, ``runs/NAME/``, which no other checkout sees: a run longer
than a session is lost where the next session gets a new checkout. ``pack`` writes what the clone holds and its
commit cannot rebuild (the checkpoints and work folders of its training stages, finished stages' outputs, the
asset stages' among them, ``dvc.lock``, ``params.yaml``, metrics and plots; not the mirror's copies in
``data/*/raw``, which ``clone-run`` copies from the checkout, DVC's cache, nor the posed scenes) into one xz tar
beside the grid's results, with a manifest::

    results/<budget>-budget/unfinished/NAME.tar.xz   the clone's files under clone/, the run's log under log/
    results/<budget>-budget/unfinished/NAME.json     commit, stage, checkpoint step, compute, sizes, sha256

Commit both. ``scripts/clone-run`` calls ``restore`` before it runs: a new clone gets the carried files, byte for
byte the files the other machine left, and its DVC cache the finished stages' outputs, so ``dvc repro`` skips those
stages and the unfinished one resumes from its checkpoint; an existing clone is used only if it is the carried
state or descends from it. ``finish`` deletes the carried files once the run has finished.

Which state of a run a clone holds: ``.git/dqpipe-carried`` in the clone records the sha256 of the archive it
was last packed into or restored from. A clone and an archive of one lineage share it; anything else is two states
of one run, and ``restore`` refuses in one line that names both.

    python -m dqpipe.carry [--budget paper] [--runs-dir runs] pack [NAME ...]   # after scripts/grid-stop
    python -m dqpipe.carry --budget paper restore NAME [--fresh]                # scripts/clone-run
    python -m dqpipe.carry --budget paper finish NAME                           # scripts/clone-run
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as dt
import fcntl
import hashlib
import json
import lzma
import os
import shutil
import subprocess
import sys
import tarfile
from pathlib import Path

import yaml

from dqpipe.errors import DqpipeError
from dqpipe.io import write_json_atomic
from dqpipe.learn.checkpoint import latest_checkpoint
from dqpipe.progress import latest_work_dir, run_progress

# In the clone's .git: never a file of the work tree, so never in the archive nor in the run's DVC experiment.
MARKER = ".git/dqpipe-carried"
BUDGET_MARKER = ".git/dqpipe-budget"
"""The budget (short | paper) scripts/clone-run made the clone for: the grids of both budgets share runs/."""
MIRROR_KEYS = ("ycb_base_url", "robotiq_base_url")
"""The ``assets`` params that name where the mirror lies on one machine: not part of what a run is."""
# The fetch stage's outputs are byte copies of the asset mirror, which scripts/clone-run copies from the checkout;
# DVC's cache and tmp are rebuilt (restore commits the finished stages' outputs again). The other asset outputs are
# carried: convert before commit 918cf77 (the paper grid's pin among them) wrote its timings into objects.json, so
# one converted again would re-run every stage after it.
NOT_CARRIED = ("data/ycb/raw/", "data/robotiq/raw/", ".dvc/cache/", ".dvc/tmp/")
# A stage's posed scenes (sac.aux_snapshots): drawn again from the run's seed on a resume, the same frames (7-10 min
# for the paper budget's 6 000 scenes), where carried they would be ~90 MB of the archive.
REDRAWN_FILES = ("snapshots.npz",)


class CarryError(DqpipeError):
    """An archive that does not belong to a run, or a run that cannot be packed or restored as asked."""


class NothingToCarry(CarryError):
    """A run that has finished or not started: ``pack`` of every clone skips it, ``pack NAME`` refuses it."""


def carry_dir(results_root: Path, budget: str) -> Path:
    """``results/<budget>-budget/unfinished``: where the grid's carried runs lie."""
    return Path(results_root) / f"{budget}-budget" / "unfinished"


def sha256_file(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def clone_commit(clone: Path) -> str:
    return subprocess.run(["git", "-C", str(clone), "rev-parse", "HEAD"], check=True, capture_output=True,
                          text=True).stdout.strip()


def carried_files(clone: Path) -> list[str]:
    """The clone's files its commit does not hold, as paths relative to it: untracked (ignored too) and modified
    tracked ones, less :data:`NOT_CARRIED`, :data:`REDRAWN_FILES` and Python's byte-code, and always
    ``params.yaml`` (what ``restore`` compares with the new clone's); sorted."""
    listed = subprocess.run(["git", "-C", str(clone), "ls-files", "-z", "--others", "--modified"], check=True,
                            capture_output=True).stdout.decode().split("\0")
    return sorted({name for name in [*listed, "params.yaml"] if name and not name.startswith(NOT_CARRIED)
                   and "__pycache__/" not in name and Path(name).name not in REDRAWN_FILES
                   and (clone / name).is_file()})


def _dvc(clone: Path, *args: str) -> str:
    """``dvc ARGS`` in ``clone`` (this environment's DVC), its stdout; a failure is a CarryError with DVC's last
    line."""
    result = subprocess.run([sys.executable, "-m", "dvc", *args], cwd=clone, capture_output=True, text=True)
    if result.returncode != 0:
        last = (result.stderr.strip().splitlines() or ["(no output)"])[-1]
        raise CarryError(f"`dvc {' '.join(args)}` failed in {clone}: {last}")
    return result.stdout


def finished_stages(clone: Path) -> list[str]:
    """The clone's DVC stages that are up to date (outputs in place, matching ``dvc.lock``), in pipeline order, up
    to the first that is not: what a resumed ``dvc repro`` skips."""
    changed = json.loads(_dvc(clone, "status", "--json") or "{}")
    stages = _dvc(clone, "stage", "list", "--name-only").split()
    done = []
    for stage in stages:
        if stage in changed:
            break
        done.append(stage)
    return done


def _lock_entries(clone: Path, stages: list[str]) -> dict:
    lock = yaml.safe_load((clone / "dvc.lock").read_text()) if (clone / "dvc.lock").exists() else {}
    return {stage: (lock or {}).get("stages", {}).get(stage) for stage in stages}


def _commit_finished_stages(clone: Path, stages: list[str]) -> None:
    """Put the restored outputs of ``stages`` into the clone's (empty) DVC cache, so that ``dvc repro`` skips them
    (an output not in the cache counts as changed), and check that DVC sees them as the carried ``dvc.lock`` does:
    ``dvc commit`` hashes the work tree again, so a file that differs from the carried run's would show here."""
    if not stages:
        return
    before = _lock_entries(clone, stages)
    _dvc(clone, "commit", "--force", "--quiet", *stages)
    after = _lock_entries(clone, stages)
    differing = [stage for stage in stages if before[stage] != after[stage]]
    if differing:
        raise CarryError(f"runs/{clone.name}'s files differ from the carried run's in stage(s) {', '.join(differing)} "
                         f"(dvc.lock): check that {clone.name}'s data/ came from the same asset mirror, or delete the "
                         "carried files to start the run afresh")
    still = set(json.loads(_dvc(clone, "status", "--json") or "{}")) & set(stages)
    if still:
        raise CarryError(f"DVC still sees stage(s) {', '.join(sorted(still))} of runs/{clone.name} as changed after "
                         "the restore: delete the carried files to start the run afresh")


@contextlib.contextmanager
def _xz_writer(path: Path, preset: int):
    """A binary stream compressed into the xz file ``path``: by ``xz`` on every core where it is installed (a
    paper-budget run in fine-tuning carries ~1.4 GB, minutes on one core at the end of a session), else by
    Python's ``lzma`` on one. Either reads back with ``tarfile``'s ``r:xz``."""
    xz = shutil.which("xz")
    if xz is None:
        with lzma.open(path, "wb", preset=preset) as stream:
            yield stream
        return
    with open(path, "wb") as out:
        process = subprocess.Popen([xz, f"-{preset}", "--threads=0", "--stdout"], stdin=subprocess.PIPE, stdout=out)
        try:
            yield process.stdin
        finally:
            process.stdin.close()
            if process.wait() != 0:
                raise CarryError(f"xz failed (exit {process.returncode}) writing {path}: check the disk space")


def _lock_is_free(lock: Path) -> bool:
    """Whether no process holds ``lock`` (``scripts/clone-run``'s flock on runs/NAME.lock)."""
    if not lock.exists():
        return True
    with open(lock) as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return False
        fcntl.flock(handle, fcntl.LOCK_UN)
    return True


def _checkpoint_compute(clone: Path, stage: str) -> dict | None:
    """``compute`` of the latest checkpoint of ``stage`` in ``clone``, if any (what trained it so far)."""
    work = latest_work_dir(clone, stage)
    found = latest_checkpoint(work / "run" / "checkpoint") if work is not None else None
    return found[1].get("compute") if found else None


def _marker(clone: Path) -> str | None:
    """The sha256 of the archive ``clone`` was last packed into or restored from, if any."""
    return (clone / MARKER).read_text().strip() if (clone / MARKER).exists() else None


def pack(clone: Path, out_dir: Path, results_runs: Path, preset: int = 6) -> dict:
    """Pack the stopped, unfinished run in ``clone`` into ``out_dir``/NAME.tar.xz and NAME.json; returns the
    manifest. ``results_runs``: the grid's finished runs (a finished run has nothing to carry).

    Refuses a running run (stop it with ``scripts/grid-stop`` first: a checkpoint is whole only after a stop) and
    an archive of the same name from another state of the run. Writes the archive, then the manifest, each
    atomically; the clone's marker last."""
    clone = Path(clone)
    name = clone.name
    if not (clone / ".git").exists():
        raise CarryError(f"{clone} is not a run clone (scripts/clone-run makes them): check the name")
    progress = run_progress(clone, results_runs)
    lock = clone.parent / f"{name}.lock"
    if progress.state == "running" or not _lock_is_free(lock):
        raise CarryError(f"{name} is running: stop it with scripts/grid-stop, then pack it")
    if progress.state == "finished":
        raise NothingToCarry(f"{name} has finished ({results_runs / name}): commit that folder, there is nothing to "
                             "carry")
    if progress.state == "not started":
        raise NothingToCarry(f"{name} has no checkpoint or finished stage yet: nothing to carry (delete runs/{name})")
    archive, manifest_path = out_dir / f"{name}.tar.xz", out_dir / f"{name}.json"
    carried = _manifest(out_dir, name)
    if carried is not None:
        if _marker(clone) != carried["sha256"]:
            raise CarryError(f"{manifest_path} holds another state of {name} than runs/{name} descends from: "
                             f"delete it (git rm) to carry runs/{name} instead, or delete runs/{name} and restore it")
    files = carried_files(clone)
    done = finished_stages(clone)
    out_dir.mkdir(parents=True, exist_ok=True)
    partial = out_dir / f".{name}.tar.xz.partial"
    log = clone.parent / f"{name}.log"
    try:
        with _xz_writer(partial, preset) as stream, tarfile.open(fileobj=stream, mode="w|") as tar:
            for rel in files:
                tar.add(clone / rel, arcname=f"clone/{rel}", recursive=False)
            if log.exists():
                tar.add(log, arcname=f"log/{name}.log")
        os.replace(partial, archive)
    finally:
        partial.unlink(missing_ok=True)
    manifest = {
        "name": name, "commit": clone_commit(clone), "state": progress.line(),
        "stage": progress.stage, "checkpoint_step": progress.checkpoint_step, "total_steps": progress.total_steps,
        "finished_stage": progress.finished_stage, "finished_stages": done,
        "compute": _checkpoint_compute(clone, progress.stage) if progress.stage else None,
        "files": len(files), "bytes": sum((clone / rel).stat().st_size for rel in files),
        "archive_bytes": archive.stat().st_size, "sha256": sha256_file(archive),
        "packed_at": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
    }
    write_json_atomic(manifest_path, manifest)
    (clone / MARKER).write_text(manifest["sha256"] + "\n")
    return manifest


# What restore reads of a manifest (pack writes them all; "stage" is None for a run between stages).
MANIFEST_TEXT_KEYS = ("sha256", "commit", "packed_at")


def _manifest(out_dir: Path, name: str) -> dict | None:
    """``out_dir``/NAME.json as ``pack`` wrote it (None where no run of that name is carried); a CarryError naming
    the file where it is not such a manifest (cut short, edited, a conflict left in it)."""
    path = out_dir / f"{name}.json"
    if not path.exists():
        return None
    fix = (f"check it out again (git checkout -- {path}), or delete it and {out_dir}/{name}.tar.xz (git rm) to "
           "start the run afresh")
    try:
        manifest = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise CarryError(f"{path} is not valid JSON: {fix}") from None
    if not isinstance(manifest, dict) or "stage" not in manifest or not all(
            isinstance(manifest.get(key), str) for key in MANIFEST_TEXT_KEYS):
        raise CarryError(f"{path} is not a manifest of `python -m dqpipe.carry pack` (it needs stage, "
                         f"{', '.join(MANIFEST_TEXT_KEYS)}): {fix}")
    return manifest


def restore(clone: Path, out_dir: Path, fresh: bool) -> dict | None:
    """Make ``clone`` hold the carried state of its run, if one is carried: a ``fresh`` clone (just made at its
    commit, profile applied) gets the archive's files; an existing one must be of the archive's lineage.
    Returns the manifest restored from (None: nothing carried, or the clone already holds it)."""
    clone = Path(clone)
    name = clone.name
    manifest = _manifest(out_dir, name)
    if manifest is None:
        return None
    archive = out_dir / f"{name}.tar.xz"
    where = f"{out_dir}/{name}.tar.xz"
    carried = f"{manifest.get('state', manifest['stage'])}, packed {manifest['packed_at']}"
    if not fresh:
        if _marker(clone) == manifest["sha256"]:
            return None
        raise CarryError(f"runs/{name} and {where} ({carried}) are two states of one run: delete runs/{name} to "
                         f"continue from the carried one, or git rm {out_dir}/{name}.* to continue runs/{name}")
    if not archive.exists():
        raise CarryError(f"{where} is missing beside its manifest: check it out (git checkout -- {out_dir}), "
                         "or delete the manifest to start the run afresh")
    if sha256_file(archive) != manifest["sha256"]:
        raise CarryError(f"{where} does not match its manifest's sha256 (a partial copy?): check it out again")
    commit = clone_commit(clone)
    if commit != manifest["commit"]:
        raise CarryError(f"{where} was packed from commit {manifest['commit'][:10]}, runs/{name} is at {commit[:10]}: "
                         f"run it with CLONE_REV={manifest['commit']}, or delete the carried files to start afresh")
    with tarfile.open(archive, "r:xz") as tar:
        members = tar.getmembers()
        params_member = next((m for m in members if m.name == "clone/params.yaml"), None)
        if params_member is None:
            raise CarryError(f"{where} holds no clone/params.yaml: not made by `python -m dqpipe.carry pack`")
        differing = _params_differing(tar.extractfile(params_member).read(), (clone / "params.yaml").read_bytes())
        if differing:
            raise CarryError(f"{where} was started with other params than runs/{name} now has ({', '.join(differing)}): "
                             "run it with the command in its log (log/ in the archive), or delete the carried files")
        clone_members = [m for m in members if m.name.startswith("clone/")]
        for member in clone_members:
            member.name = member.name.removeprefix("clone/")
        tar.extractall(clone, members=clone_members, filter="data")
        log_member = next((m for m in members if m.name == f"log/{name}.log"), None)
        log_text = tar.extractfile(log_member).read() if log_member is not None else b""
    _commit_finished_stages(clone, manifest.get("finished_stages", []))
    with open(clone.parent / f"{name}.log", "ab") as log:
        log.write(log_text)
    (clone / MARKER).write_text(manifest["sha256"] + "\n")
    return manifest


def _params_differing(carried: bytes, new: bytes) -> list[str]:
    """The dotted params in which two params.yaml texts differ, but for where the mirror lies (:data:`MIRROR_KEYS`):
    a run packed in one checkout continues in a clone of another path, whose clone-run points at its own mirror.
    (The carried params.yaml is restored over the new one, as the carried dvc.lock records it.)"""
    import yaml

    from dqpipe.report.configurations import flatten_params

    mirror = {f"assets.{key}" for key in MIRROR_KEYS}

    def flat(text: bytes) -> dict:
        return {key: value for key, value in flatten_params(yaml.safe_load(text) or {}).items() if key not in mirror}

    a, b = flat(carried), flat(new)
    return sorted(key for key in a.keys() | b.keys() if a.get(key, "<missing>") != b.get(key, "<missing>"))


def clone_budget(clone: Path) -> str | None:
    """The budget scripts/clone-run made ``clone`` for (None: a clone made before it said so)."""
    marker = Path(clone) / BUDGET_MARKER
    return marker.read_text().strip() if marker.exists() else None


def finish(name: str, out_dir: Path) -> list[Path]:
    """Delete the carried files of the finished run ``name``; returns the paths deleted (to commit with it)."""
    removed = [path for path in (out_dir / f"{name}.tar.xz", out_dir / f"{name}.json") if path.exists()]
    for path in removed:
        path.unlink()
    return removed


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m dqpipe.carry", description=__doc__.split("\n\n")[0])
    parser.add_argument("--budget", default="paper", choices=("short", "paper"), help="the grid: its results folder")
    parser.add_argument("--runs-dir", type=Path, default=Path("runs"))
    parser.add_argument("--results-root", type=Path, default=Path("results"))
    commands = parser.add_subparsers(dest="command", required=True)
    pack_cmd = commands.add_parser("pack", help="pack stopped unfinished runs (default: every one in --runs-dir)")
    pack_cmd.add_argument("names", nargs="*")
    restore_cmd = commands.add_parser("restore", help="give runs/NAME the carried state of its run, if any")
    restore_cmd.add_argument("name")
    restore_cmd.add_argument("--fresh", action="store_true", help="runs/NAME was just cloned")
    finish_cmd = commands.add_parser("finish", help="delete the carried files of a finished run")
    finish_cmd.add_argument("name")
    args = parser.parse_args(argv)
    out_dir = carry_dir(args.results_root, args.budget)
    results_runs = args.results_root / f"{args.budget}-budget" / "runs"
    try:
        if args.command == "pack":
            clones = ([args.runs_dir / name for name in args.names] if args.names else
                      sorted(d for d in args.runs_dir.glob("*/") if (d / ".git").exists()))
            if not clones:
                raise CarryError(f"no run clones in {args.runs_dir}/: nothing to pack")
            refused = 0
            for clone in clones:
                try:
                    budget = clone_budget(clone)
                    if budget not in (None, args.budget):
                        # The short and the paper grid share runs/: a clone of the other is packed by its own budget.
                        if not args.names:
                            continue
                        raise CarryError(f"runs/{clone.name} is a {budget} run: pack it with --budget {budget}")
                    manifest = pack(clone, out_dir, results_runs)
                except NothingToCarry:
                    if args.names:
                        raise
                    continue
                except CarryError as exc:
                    if args.names:
                        raise
                    # One clone refused (running, say) leaves the others to pack: each said, then exit 2.
                    print(f"error: {exc}", file=sys.stderr)
                    refused += 1
                    continue
                print(f"carry: {manifest['state']} -> {out_dir}/{manifest['name']}.tar.xz "
                      f"({manifest['archive_bytes'] / 2**20:.1f} MiB of {manifest['bytes'] / 2**20:.0f}): "
                      f"commit it with git add {out_dir}/{manifest['name']}.*")
            if refused:
                return 2
        elif args.command == "restore":
            manifest = restore(args.runs_dir / args.name, out_dir, args.fresh)
            if manifest is not None:
                print(f"carry: runs/{args.name} continues from the carried {manifest.get('state', manifest['stage'])}")
        else:
            for path in finish(args.name, out_dir):
                print(f"carry: {args.name} finished: deleted {path} (commit its removal with the run)")
    except (DqpipeError, OSError, tarfile.TarError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
