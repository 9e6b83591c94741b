"""python -m dqpipe.carry: an unfinished grid run packed in one checkout and continued in a new clone of another."""

import fcntl
import json
import shutil
import subprocess
import sys
import tarfile
from pathlib import Path

import pytest

from dqpipe.carry import MARKER, CarryError, carried_files, main, pack, restore

ROOT = Path(__file__).resolve().parents[1]
NAME = "dq-learn-s2-bf16"


def git(*args, cwd: Path) -> str:
    return subprocess.run(["git", *args], cwd=cwd, check=True, capture_output=True, text=True).stdout.strip()


# A pipeline like the project's in miniature: fetch copies the mirror (byte for byte), convert writes a timing
# into its output (as the grid's pinned convert does into objects.json), pretrain persists its work folder.
DVC_YAML = """stages:
  fetch:
    cmd: mkdir -p data/ycb/raw && echo mirror > data/ycb/raw/x
    outs: [data/ycb/raw]
  convert:
    cmd: date +%s%N > data/ycb/objects.json
    deps: [data/ycb/raw]
    outs: [data/ycb/objects.json]
  pretrain:
    cmd: echo trained > models/pretrain/final_model.zip
    deps: [data/ycb/objects.json]
    outs:
      - models/pretrain:
          persist: true
"""


@pytest.fixture
def checkout(tmp_path) -> Path:
    """A DVC project with one commit (params.yaml, dvc.yaml, .gitignore like the project's), as clone-run's
    origin."""
    origin = tmp_path / "origin"
    origin.mkdir()
    git("init", "-q", cwd=origin)
    subprocess.run([sys.executable, "-m", "dvc", "init", "-q"], cwd=origin, check=True)
    shutil.copy(ROOT / "params.yaml", origin / "params.yaml")
    (origin / "dvc.yaml").write_text(DVC_YAML)
    (origin / ".gitignore").write_text("/models/\n/data/\n")
    git("add", "-A", cwd=origin)
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "-m", "pin", cwd=origin)
    return origin


def dvc(*args: str, cwd: Path) -> str:
    return subprocess.run([sys.executable, "-m", "dvc", *args], cwd=cwd, check=True, capture_output=True,
                          text=True).stdout


def new_clone(origin: Path, runs: Path, params_edit: str = "", mirror: str = "mirror") -> Path:
    """A clone as scripts/clone-run makes one: detached at the origin's commit, the mirror's files copied from the
    checkout, params set by the run's profile."""
    clone = runs / NAME
    runs.mkdir(parents=True, exist_ok=True)
    subprocess.run(["git", "clone", "-q", str(origin), str(clone)], check=True)
    git("checkout", "-q", "--detach", git("rev-parse", "HEAD", cwd=origin), cwd=clone)
    (clone / "data" / "ycb" / "raw").mkdir(parents=True)
    (clone / "data" / "ycb" / "raw" / "x").write_text(f"{mirror}\n")
    if params_edit:
        with open(clone / "params.yaml", "a") as params:
            params.write(params_edit)
    return clone


def train_until_stopped(clone: Path, step: int) -> dict[str, bytes]:
    """Run the asset stages, then leave what a stopped pre-training stage leaves (checkpoint, work metrics) with
    byte code beside it; returns the files that must be carried, by path."""
    dvc("repro", "convert", cwd=clone)
    checkpoint = clone / "models" / ".pretrain.work" / "d5fcd00516d48259" / "run" / "checkpoint"
    checkpoint.mkdir(parents=True)
    work = "models/.pretrain.work/d5fcd00516d48259"
    made = {
        f"{work}/run/checkpoint/state.json":
            json.dumps({"steps": step, "compute": {"precision": "bf16", "processor": "Xeon"}}).encode(),
        f"{work}/run/checkpoint/replay_buffer.pkl": bytes(range(256)) * 400,
        f"{work}/metrics/episodes.csv": b"step,episode\n40,1\n",
        f"{work}/snapshots.npz": b"posed scenes, drawn again from the seed",
        "src/__pycache__/x.pyc": b"byte code",
    }
    for rel, data in made.items():
        (clone / rel).parent.mkdir(parents=True, exist_ok=True)
        (clone / rel).write_bytes(data)
    (clone.parent / f"{NAME}.log").write_text("pretrain: resuming\n")
    carried = ["dvc.lock", "params.yaml", "data/ycb/objects.json", *[rel for rel in made if "run/" in rel or
                                                                     "metrics/" in rel]]
    return {rel: (clone / rel).read_bytes() for rel in carried}


def test_a_packed_run_continues_byte_for_byte_in_a_new_clone_of_another_checkout(checkout, tmp_path):
    here, there = tmp_path / "here", tmp_path / "there"
    clone = new_clone(checkout, here / "runs", "\n# profile learn\n")
    expected = train_until_stopped(clone, 1200)
    # Not the mirror's copies, DVC's cache and tmp, byte code, nor the posed scenes.
    assert carried_files(clone) == sorted(expected)
    carry = here / "results" / "paper-budget" / "unfinished"
    manifest = pack(clone, carry, here / "results" / "paper-budget" / "runs")
    assert manifest["stage"] == "pretrain" and manifest["checkpoint_step"] == 1200
    assert manifest["finished_stages"] == ["fetch", "convert"]
    assert manifest["compute"] == {"precision": "bf16", "processor": "Xeon"}
    assert manifest["commit"] == git("rev-parse", "HEAD", cwd=checkout)
    assert manifest["files"] == len(expected) and manifest["archive_bytes"] < manifest["bytes"]
    assert json.loads((carry / f"{NAME}.json").read_text()) == manifest
    assert (clone / MARKER).read_text().strip() == manifest["sha256"]
    assert not list(carry.glob(".*partial"))

    # Another checkout (the archive came with git): a new clone at the same commit with the same profile.
    shutil.copytree(carry, there / "results" / "paper-budget" / "unfinished")
    fresh = new_clone(checkout, there / "runs", "\n# profile learn\n")
    (there / "runs" / f"{NAME}.log").write_text("clone-run: started\n")
    assert restore(fresh, there / "results" / "paper-budget" / "unfinished", fresh=True) == manifest
    for rel, data in expected.items():
        assert (fresh / rel).read_bytes() == data, rel
    # DVC skips the finished stages: convert's output (with its timing) was carried and is in the cache again (an
    # output missing from the cache counts as changed: convert, and so every stage after it, ran again).
    assert json.loads(dvc("status", "--json", cwd=fresh)).keys() == {"pretrain"}
    assert "Stage 'convert' didn't change, skipping" in dvc("repro", "convert", cwd=fresh)
    assert (fresh / "data/ycb/objects.json").read_bytes() == expected["data/ycb/objects.json"]
    assert (there / "runs" / f"{NAME}.log").read_text() == "clone-run: started\npretrain: resuming\n"
    # The same clone again (the next clone-run of it): it holds the carried state, nothing to do.
    assert restore(fresh, there / "results" / "paper-budget" / "unfinished", fresh=False) is None
    # It trains on and is packed again: the new archive replaces the one it came from.
    (fresh / "models/.pretrain.work/d5fcd00516d48259/run/checkpoint/state.json").write_text('{"steps": 2400}')
    again = pack(fresh, there / "results" / "paper-budget" / "unfinished", there / "results" / "paper-budget" / "runs")
    assert again["checkpoint_step"] == 2400 and again["sha256"] != manifest["sha256"]


def test_restore_refuses_a_clone_or_an_archive_of_another_state_in_one_line(checkout, tmp_path, capsys):
    here = tmp_path / "here"
    clone = new_clone(checkout, here / "runs")
    train_until_stopped(clone, 800)
    carry = here / "results" / "paper-budget" / "unfinished"
    pack(clone, carry, here / "results" / "paper-budget" / "runs")
    args = ["--runs-dir", str(here / "runs"), "--results-root", str(here / "results")]

    # A local clone without the carried state's marker (e.g. never packed, or restored from an older archive) is
    # another state of the run than the archive.
    (clone / MARKER).unlink()
    assert main([*args, "restore", NAME]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "two states of one run" in err and f"delete runs/{NAME}" in err
    with pytest.raises(CarryError, match="another state"):
        pack(clone, carry, here / "results" / "paper-budget" / "runs")

    # A new clone with other params than the carried run's: refused, naming them.
    shutil.rmtree(clone)
    other = new_clone(checkout, here / "runs")
    text = (other / "params.yaml").read_text()
    (other / "params.yaml").write_text(text.replace("\nseed: 1 ", "\nseed: 2 ", 1).replace("gamma: 0.99", "gamma: 0.95", 1))
    with pytest.raises(CarryError, match=r"other params than runs/\S+ now has \(sac.gamma, seed\)"):
        restore(other, carry, fresh=True)
    shutil.rmtree(other)
    # A new clone whose copies of the mirror differ from those the carried run's finished stages used.
    elsewhere = new_clone(checkout, here / "runs", mirror="another mirror")
    with pytest.raises(CarryError, match="differ from the carried run's in stage.s. fetch"):
        restore(elsewhere, carry, fresh=True)
    shutil.rmtree(elsewhere)
    # A new clone at another commit.
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "--allow-empty", "-m", "later", cwd=checkout)
    later = new_clone(checkout, here / "runs")
    with pytest.raises(CarryError, match="CLONE_REV="):
        restore(later, carry, fresh=True)
    shutil.rmtree(later)
    # A damaged archive (e.g. a partial copy) is refused before anything is extracted.
    archive = carry / f"{NAME}.tar.xz"
    archive.write_bytes(archive.read_bytes()[:-100])
    git("checkout", "-q", "HEAD~1", cwd=checkout)
    broken = new_clone(checkout, here / "runs")
    assert main([*args, "restore", NAME, "--fresh"]) == 2
    assert "sha256" in capsys.readouterr().err
    assert not (broken / "dvc.lock").exists()


def test_a_run_carried_from_a_checkout_at_another_path_continues_with_its_own_mirror_urls(checkout, tmp_path):
    """clone-run points a new clone's assets.*_base_url at the mirror beside its checkout. Regression: restore
    compared params.yaml byte for byte, so a run packed in /a/main could not continue in /b/main ("started with
    other params")."""
    clone = new_clone(checkout, tmp_path / "a" / "runs")
    expected = train_until_stopped(clone, 800)
    carry = tmp_path / "a" / "results" / "paper-budget" / "unfinished"
    pack(clone, carry, tmp_path / "a" / "results" / "paper-budget" / "runs")
    there = tmp_path / "b dir"
    shutil.copytree(carry, there / "results" / "paper-budget" / "unfinished")
    fresh = new_clone(checkout, there / "runs")
    text = (fresh / "params.yaml").read_text()
    moved = text.replace("ycb_base_url: ", "ycb_base_url: file:///b/shared/assets/ycb #", 1)
    assert moved != text
    (fresh / "params.yaml").write_text(moved)
    assert restore(fresh, there / "results" / "paper-budget" / "unfinished", fresh=True) is not None
    # The carried params, as the carried dvc.lock records them.
    assert (fresh / "params.yaml").read_bytes() == expected["params.yaml"]


def test_pack_all_packs_each_clone_of_its_budget_and_says_which_it_could_not(checkout, tmp_path, capsys):
    """The short and the paper grid share runs/. Regressions: ``pack`` without names packed a short run into the
    paper grid's folder (where its own grid's restore never looks); and one clone refused (running) stopped the
    pack of every clone after it."""
    runs, results = tmp_path / "runs", tmp_path / "results"
    clone = new_clone(checkout, runs)
    train_until_stopped(clone, 400)
    for name, budget in (("a-running", "paper"), ("b-short", "short"), ("c-stopped", "paper")):
        shutil.copytree(clone, runs / name)
        (runs / name / ".git" / "dqpipe-budget").write_text(budget + "\n")
        shutil.copy(runs / f"{NAME}.log", runs / f"{name}.log")
    shutil.rmtree(clone)
    args = ["--runs-dir", str(runs), "--results-root", str(results)]
    with open(runs / "a-running.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        assert main([*args, "pack"]) == 2
    captured = capsys.readouterr()
    assert captured.err.count("\n") == 1 and "a-running" in captured.err and "grid-stop" in captured.err
    carry = results / "paper-budget" / "unfinished"
    assert sorted(p.name for p in carry.iterdir()) == ["c-stopped.json", "c-stopped.tar.xz"]
    assert main([*args, "pack", "b-short"]) == 2
    assert "runs/b-short is a short run: pack it with --budget short" in capsys.readouterr().err
    assert main([*args, "--budget", "short", "pack", "b-short"]) == 0
    assert (results / "short-budget" / "unfinished" / "b-short.tar.xz").exists()


def test_pack_refuses_a_running_a_finished_and_a_not_started_run(checkout, tmp_path, capsys):
    runs, results = tmp_path / "runs", tmp_path / "results" / "paper-budget"
    clone = new_clone(checkout, runs)
    carry = results / "unfinished"
    with pytest.raises(CarryError, match="nothing to carry"):
        pack(clone, carry, results / "runs")  # not started
    train_until_stopped(clone, 400)
    with open(runs / f"{NAME}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)  # as scripts/clone-run holds it while the run runs
        with pytest.raises(CarryError, match="grid-stop"):
            pack(clone, carry, results / "runs")
    finished = results / "runs" / NAME
    (finished / "metrics").mkdir(parents=True)
    (finished / "metrics" / "eval.json").write_text("{}")
    (finished / "git-revision").write_text(git("rev-parse", "HEAD", cwd=clone) + "\n")
    with pytest.raises(CarryError, match="has finished"):
        pack(clone, carry, results / "runs")
    # pack without names skips it; finish deletes the carried files of a finished run.
    assert main(["--runs-dir", str(runs), "--results-root", str(tmp_path / "results"), "pack"]) == 0
    assert not carry.exists()
    carry.mkdir()
    (carry / f"{NAME}.json").write_text("{}")
    (carry / f"{NAME}.tar.xz").write_bytes(b"")
    assert main(["--runs-dir", str(runs), "--results-root", str(tmp_path / "results"), "finish", NAME]) == 0
    assert list(carry.iterdir()) == [] and "commit its removal" in capsys.readouterr().out


def test_an_archive_cannot_write_outside_the_clone(checkout, tmp_path):
    runs = tmp_path / "runs"
    clone = new_clone(checkout, runs)
    carry = tmp_path / "unfinished"
    carry.mkdir()
    archive = carry / f"{NAME}.tar.xz"
    evil = tmp_path / "evil.txt"
    evil.write_text("x")
    with tarfile.open(archive, "w:xz") as tar:
        tar.add(clone / "params.yaml", arcname="clone/params.yaml")
        tar.add(evil, arcname="clone/../../escaped.txt")
    from dqpipe.carry import sha256_file

    (carry / f"{NAME}.json").write_text(json.dumps({
        "sha256": sha256_file(archive), "commit": git("rev-parse", "HEAD", cwd=clone), "stage": "pretrain",
        "packed_at": "now"}))
    with pytest.raises(tarfile.TarError):
        restore(clone, carry, fresh=True)
    assert not (tmp_path / "escaped.txt").exists()


def test_pack_compresses_without_the_xz_program_too(checkout, tmp_path, monkeypatch):
    """Where ``xz`` is not installed, Python's lzma writes the same kind of archive (one core)."""
    clone = new_clone(checkout, tmp_path / "runs")
    expected = train_until_stopped(clone, 400)
    monkeypatch.setattr("dqpipe.carry.shutil.which", lambda name: None)
    manifest = pack(clone, tmp_path / "unfinished", tmp_path / "results")
    with tarfile.open(tmp_path / "unfinished" / f"{NAME}.tar.xz", "r:xz") as tar:
        names = tar.getnames()
    assert sorted(names) == sorted([f"clone/{rel}" for rel in expected] + [f"log/{NAME}.log"])
    assert manifest["files"] == len(expected)


@pytest.mark.parametrize("text", ['{"sta', "{}", "[1]", '{"stage": "pretrain", "sha256": 1, "commit": "c", "packed_at": "now"}'])
def test_a_damaged_manifest_is_one_line_naming_it_and_the_fix(tmp_path, capsys, text):
    carry = tmp_path / "results" / "paper-budget" / "unfinished"
    carry.mkdir(parents=True)
    (carry / f"{NAME}.json").write_text(text)
    args = ["--runs-dir", str(tmp_path / "runs"), "--results-root", str(tmp_path / "results")]
    assert main([*args, "restore", NAME, "--fresh"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: ") and f"{carry}/{NAME}.json" in err
    assert f"git checkout -- {carry}/{NAME}.json" in err and f"{NAME}.tar.xz" in err
    with pytest.raises(CarryError):
        restore(tmp_path / "runs" / NAME, carry, fresh=False)
