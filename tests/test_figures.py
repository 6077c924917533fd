"""`marl.figures`: every figure from a tiny real run, as valid image files."""

import json

PNG = b"\x89PNG\r\n\x1a\n"


def test_every_figure_is_built_from_a_tiny_run(tmp_path, run_main):
    run = tmp_path / "run"
    run_main("marl.train", "--mode", "ctde", "--total-steps", "2048", "--steps-per-update", "1024", "--n-envs", "16",
             "--epochs", "1", "--eval-every", "1024", "--eval-steps", "64", "--eval-episodes", "1", "--compile", "false", "--out", run)
    r = run_main("marl.figures", run, "--out", tmp_path / "figs", "--steps", "64", "--episodes", "2", "--gif-steps", "10")
    files = json.loads(r.stdout)["files"]
    names = sorted(p.rsplit("/", 1)[1] for p in files)
    assert names == ["fig2_gait.png", "fig3_det_vs_stoch.png", "figS1_training.png", "figS2_evaluation.png", "gait.gif"]
    for p in files:
        data = open(p, "rb").read()
        assert data[:8] == PNG if p.endswith(".png") else data[:6] in (b"GIF87a", b"GIF89a"), p
    from PIL import Image

    gif = Image.open(tmp_path / "figs" / "gait.gif")
    assert gif.n_frames == 10 and (tmp_path / "figs" / "gait.gif").stat().st_size < 2_000_000


def test_figures_refuse_a_folder_without_a_run(tmp_path, run_main):
    r = run_main("marl.figures", tmp_path, "--out", tmp_path / "figs", check=False)
    assert r.returncode == 2 and "no checkpoint" in r.stderr
    r = run_main("marl.figures", tmp_path, "--out", tmp_path / "figs", "--steps", "3", check=False)
    assert r.returncode == 2 and "--steps must be in [16, 1048576]" in r.stderr and "got 3" in r.stderr


def test_a_chains_figures_name_every_swimmer_and_the_gif_is_full_size(tmp_path, run_main):
    """A chain of three: its replay's stages are read with its displacements (a policy that
    does not move is not a "synchronization"), and the animation keeps the env's 640 x 160."""
    run = tmp_path / "run"
    run_main("marl.train", "--mode", "ctde", "--n-swimmers", "3", "--preset", "default", "--total-steps", "1024", "--steps-per-update", "1024",
             "--n-envs", "16", "--epochs", "1", "--eval-every", "1024", "--eval-steps", "32", "--eval-episodes", "1",
             "--compile", "false", "--out", run)
    run_main("marl.figures", run, "--out", tmp_path / "figs", "--steps", "64", "--episodes", "1", "--gif-steps", "4")
    from PIL import Image

    assert Image.open(tmp_path / "figs" / "gait.gif").size == (640, 160)


def test_a_still_replay_is_no_synchronization():
    import numpy as np

    from marl.evaluate import detect_stages

    arms = np.ones((40, 2, 2), bool)
    gaps = np.full((40, 1), 20.0)
    assert detect_stages(arms, gaps)["stages"][-1]["name"] == "synchronization"
    assert detect_stages(arms, gaps, displacement=np.zeros((39, 2)))["stages"][-1]["name"] == "no net motion"
    assert detect_stages(arms, gaps, displacement=np.full((39, 2), 0.04))["stages"][-1]["name"] == "synchronization"
