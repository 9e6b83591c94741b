"""Evaluation videos: real agents on the real scene, written as GIFs that fit the commit limit."""

import numpy as np
import pytest
from PIL import Image

from dqpipe.env import ReachEnv
from dqpipe.errors import ConfigError
from dqpipe.learn.agent import make_agent
from dqpipe.video import main, render_videos


@pytest.fixture(scope="module")
def saved_models(short_episode_params, scene_assets, tmp_path_factory):
    """Two untrained agents with different seeds (what they do does not matter, only that they act)."""
    root = tmp_path_factory.mktemp("video_models")
    env = ReachEnv(params=short_episode_params, object_ids=short_episode_params.objects.train,
                   scene_dir=scene_assets.scene_dir,
                   objects_manifest=scene_assets.objects_manifest, privileged=True)
    paths = {}
    for label, seed in (("dq", 1), ("euler", 2)):
        make_agent(env, short_episode_params.sac, seed).save(root / f"{label}.zip")
        paths[label] = root / f"{label}.zip"
    env.close()
    return paths


def test_one_gif_per_episode_with_both_agents_on_the_same_episode(short_episode_params, scene_assets, saved_models, tmp_path):
    written = render_videos(short_episode_params, saved_models, tmp_path, scene_dir=scene_assets.scene_dir,
                            objects_manifest=scene_assets.objects_manifest, episodes=2, resolution=48)
    assert [w["episode"] for w in written] == [0, 1]
    for item in written:
        with Image.open(item["path"]) as gif:
            assert gif.n_frames == short_episode_params.env.max_steps + 1  # the reset and every step
            assert gif.size == (2 * 48, 2 * 48)  # (front | wrist) per agent, one row each
            gif.seek(gif.n_frames - 1)
            last = np.asarray(gif.convert("RGB"))
        assert last[:48].std() > 5 and last[48:].std() > 5  # real renders in both rows
        assert item["bytes"] < 2 * 1024 * 1024


def test_an_oversized_gif_drops_frames_until_it_fits(short_episode_params, scene_assets, saved_models, tmp_path):
    full = render_videos(short_episode_params, {"dq": saved_models["dq"]}, tmp_path / "full", scene_dir=scene_assets.scene_dir,
                         objects_manifest=scene_assets.objects_manifest, episodes=1, resolution=64)[0]
    limit = full["bytes"] * 3 // 4
    small = render_videos(short_episode_params, {"dq": saved_models["dq"]}, tmp_path / "small", scene_dir=scene_assets.scene_dir,
                          objects_manifest=scene_assets.objects_manifest, episodes=1, resolution=64, max_bytes=limit)[0]
    assert small["bytes"] <= limit and small["frame_step"] > 1 and small["frames"] < full["frames"]
    assert not list((tmp_path / "small").glob("*.tmp"))


def test_bad_model_arguments_get_one_line_with_the_fix(short_episode_params, scene_assets, tmp_path, capsys):
    assert main(["--model", "dq", "--out", str(tmp_path)]) == 2
    assert "must be LABEL=PATH" in capsys.readouterr().err
    (tmp_path / "a-file").write_text("")  # regression: a FileExistsError traceback
    assert main(["--model", "dq=x.zip", "--out", str(tmp_path / "a-file")]) == 2
    assert "is a file: give a folder" in capsys.readouterr().err
    with pytest.raises(ConfigError, match="not found: run `dvc repro finetune`"):
        render_videos(short_episode_params, {"dq": tmp_path / "missing.zip"}, tmp_path, scene_dir=scene_assets.scene_dir,
                      objects_manifest=scene_assets.objects_manifest)


def test_a_gif_that_fails_to_write_leaves_no_temporary_file(tmp_path, monkeypatch):
    """Regression: the GIF was saved to a fixed ``<name>.gif.tmp`` beside it, which an error or a kill left behind."""
    import numpy as np
    from PIL import Image

    from dqpipe.video import write_gif

    def fail(self, fp, *args, **kwargs):
        fp.write(b"GIF89a half")
        raise KeyboardInterrupt

    monkeypatch.setattr(Image.Image, "save", fail)
    with pytest.raises(KeyboardInterrupt):
        write_gif([np.zeros((8, 8, 3), np.uint8)] * 2, tmp_path / "ep0.gif", max_bytes=1 << 20)
    assert list(tmp_path.iterdir()) == []
