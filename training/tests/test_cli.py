"""The four subcommands chained on a few real frames at a tiny size: prepare -> train -> export -> evaluate."""

import json

from ascore_train.cli import main
from ascore_train.contract import read_contract


def test_prepare_train_export_evaluate(redkitchen, tmp_path, capsys):
    dataset = ["--dataset", str(redkitchen)]
    assert (
        main(
            ["prepare", *dataset, "--frames", "0,30,60", "--cache", str(tmp_path / "cache")]
            + ["--height", "48", "--width", "64"]
        )
        == 0
    )
    cache = tmp_path / "cache" / "48x64"
    assert json.loads((cache / "manifest.json").read_text())["frames"] == [
        "frame-000000",
        "frame-000030",
        "frame-000060",
    ]
    run = tmp_path / "run"
    assert (
        main(
            [
                "train",
                "--cache",
                str(cache),
                "--out",
                str(run),
                "--iterations",
                "3",
                "--batch-size",
                "2",
                "--workers",
                "0",
            ]
        )
        == 0
    )
    model = tmp_path / "scene.onnx"
    assert main(["export", "--checkpoint", str(run / "checkpoint.pt"), "--out", str(model)]) == 0
    contract = read_contract(model)
    assert contract["training"]["frames"] == 3 and contract["training"]["iterations"] == 3
    assert contract["input"]["height"] == 48 and contract["input"]["width"] == 64
    out = tmp_path / "eval.json"
    assert main(["evaluate", "--model", str(model), *dataset, "--frames", "400,401", "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["summary"]["frames"] == 2 and len(report["frames"]) == 2
    # The measured accuracy can be written back into the contract.
    assert (
        main(["export", "--checkpoint", str(run / "checkpoint.pt"), "--out", str(model), "--accuracy", str(out)]) == 0
    )
    assert read_contract(model)["accuracy"]["frames"] == 2
    assert "parity" in capsys.readouterr().out
