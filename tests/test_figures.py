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
