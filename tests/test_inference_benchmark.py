"""benchmarks/inference.py labels its rows with the networks it runs."""
from benchmarks.inference import main
from monopcc.inference.model_file import bundled_model_path


def test_rows_name_the_models_networks_with_model(capsys):
    assert main(["--model", str(bundled_model_path()), "--nets", "lite,monovit", "--sizes", "64x96",
                 "--backends", "fp32,channels_last", "--repeats", "2"]) == 0
    out = capsys.readouterr().out
    assert "efficientnet_lite0 DepthNet + PoseNet (weights of monopcc_efficientnet_synthetic.pt) at 64×96" in out
    assert out.count("DepthNet + PoseNet") == 1  # one model: one table, whatever --nets says
    assert "lite DepthNet" not in out and "monovit" not in out


def test_rows_name_the_random_networks_without_model(capsys):
    assert main(["--nets", "lite", "--sizes", "64x96", "--backends", "fp32", "--repeats", "1"]) == 0
    out = capsys.readouterr().out
    assert "lite DepthNet + PoseNet (random weights) at 64×96" in out and "efficientnet" not in out
