"""compare's wording on identical inputs (issue 15): no "most different dimension" when W1 = 0, no "A: A:"."""

from __future__ import annotations

from pathlib import Path

import pytest
from fixtures.compare_synthetic import write_synthetic_dataset

import tools.compare.core
from tools.compare import compare_datasets
from tools.compare.__main__ import main
from tools.compare.core import distinct_labels
from tools.compare.plots import side_caption


def test_side_captions_never_double_the_side() -> None:
    assert side_caption("A", "sample") == "A: sample"
    assert side_caption("A", "sample (A)") == "sample (A)"
    assert side_caption("B", "B: sample") == "B: sample"
    assert side_caption("A", "B-roll") == "A: B-roll"


def test_same_names_get_told_apart() -> None:
    assert distinct_labels("sample", "outputs/sample", "teleop/sample") == ("outputs/sample", "teleop/sample")
    assert distinct_labels("sample", "outputs/sample", "outputs/sample") == ("sample (A)", "sample (B)")
    assert distinct_labels("user/ds", "user/ds", "user/ds") == ("user/ds (A)", "user/ds (B)")


@pytest.mark.slow
def test_identical_inputs_name_no_most_different_dimension(tmp_path: Path, capsys: pytest.CaptureFixture,
                                                           monkeypatch: pytest.MonkeyPatch) -> None:
    ds = write_synthetic_dataset(tmp_path / "sample", seed=3, episodes=3, frames=8)
    out = tmp_path / "report"
    res = compare_datasets(ds, ds, out, max_frames=12, permutations=2)
    assert res["top_distances"] and all(r["w1"] == 0 for r in res["top_distances"])
    assert (res["a"]["label"], res["b"]["label"]) == ("sample (A)", "sample (B)")
    html = (out / "report.html").read_text()
    assert "Most different dimension:" not in html
    assert "No dimension differs: W1 = 0 in every dimension compared." in html
    assert "none (W1 = 0 in every dimension compared)" in html  # the summary line
    assert "A: A:" not in html and "B: B:" not in html

    # the command line prints the same result (not computed a second time: that is tested elsewhere)
    monkeypatch.setattr(tools.compare.core, "compare_datasets", lambda *a, **k: res)
    capsys.readouterr()
    assert main([str(ds), str(ds), "--out", str(tmp_path / "cli")]) == 0
    printed = capsys.readouterr().out
    assert "most different:" not in printed and "no dimension differs" in printed
