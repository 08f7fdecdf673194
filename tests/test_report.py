import json
import shutil

import pytest
from conftest import REPO

from agcnn.report import format_table, update_readme

SECTIONS = ("table1", "permutation", "calibration", "qmc", "deploy", "onvehicle", "onvehicle_eth_ucy", "training")


def test_readme_sections_are_generated_from_the_committed_results(tmp_path):
    results = tmp_path / "results"
    results.mkdir()
    for path in (REPO / "results").glob("*.json"):
        shutil.copy(path, results)
    readme = tmp_path / "README.md"
    readme.write_text("".join(f"# {name}\n<!-- BEGIN {name} -->\nstale\n<!-- END {name} -->\n" for name in SECTIONS))
    assert set(update_readme(readme, results)) == set(SECTIONS)
    text = readme.read_text()
    assert "stale" not in text
    table = json.loads((results / "eth_ucy.json").read_text())
    assert format_table(table) in text
    official = table["average"]["social-stgcnn-official"]
    assert f"| {official['bon_ped_ade']:.2f}/{official['bon_ped_fde']:.2f} |" in text
    assert (results / "eth_ucy_calibration.png").stat().st_size > 10_000
    assert (results / "on_vehicle.png").stat().st_size > 10_000


def test_readme_without_markers_is_an_error(tmp_path):
    results = tmp_path / "results"
    results.mkdir()
    shutil.copy(REPO / "results" / "benchmark.json", results)
    readme = tmp_path / "README.md"
    readme.write_text("# no generated sections here\n")
    with pytest.raises(ValueError, match="no section markers <!-- BEGIN deploy -->"):
        update_readme(readme, results)
