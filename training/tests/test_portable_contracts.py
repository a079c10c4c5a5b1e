"""Regression (issue 20): the bundled models' contracts carried the build machine's absolute dataset path. A scene
file records the dataset's folder name, layout, split and frame count, never where it was read from."""

from pathlib import PurePosixPath, PureWindowsPath

import pytest

from ascore_train.contract import read_contract
from ascore_train.data import open_dataset, portable_summary

from .conftest import REPO_ROOT


def strings(value):
    if isinstance(value, dict):
        for item in value.values():
            yield from strings(item)
    elif isinstance(value, list):
        for item in value:
            yield from strings(item)
    elif isinstance(value, str):
        yield value


def looks_like_a_path_of_this_machine(text: str) -> bool:
    return PurePosixPath(text).is_absolute() or PureWindowsPath(text).is_absolute() or text.startswith(("../", "~"))


@pytest.mark.parametrize("name", ["redkitchen.onnx", "redkitchen-sparse.onnx"])
def test_no_string_in_a_bundled_contract_is_an_absolute_path(name):
    contract = read_contract(REPO_ROOT / "models" / name)
    paths = [text for text in strings(contract) if looks_like_a_path_of_this_machine(text)]
    assert paths == [], f"{name}: {paths}"
    assert contract["training"]["dataset"]["name"] == "7scenes-redkitchen"


def test_dataset_summaries_name_the_folder_and_old_manifests_are_made_portable(redkitchen):
    summary = open_dataset(redkitchen).summary()
    assert "root" not in summary and summary["name"] == redkitchen.name
    old = {"root": "/home/someone/data/7scenes-redkitchen", "layout": "flat", "frames": 2}
    assert portable_summary(old) == {"name": "7scenes-redkitchen", "layout": "flat", "frames": 2}
    assert portable_summary(summary) == summary
