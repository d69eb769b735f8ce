"""The notebooks run, the command line works, files round-trip safely."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from helpers import SILVERBOX, silverbox_path

from jaxcmsd import cli
from jaxcmsd.io import atomic_write, load_npz, save_json, save_npz

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_runs(path, monkeypatch):
    if path.stem == "05_silverbox":
        # Real data: skipped naming the file when it is missing, failed under CI.
        monkeypatch.setenv("SILVERBOX_CSV", str(silverbox_path()))
    elif path.stem == "06_greybox" and (
        os.environ.get("CI") == "true" or (SILVERBOX / "SNLS80mV.csv").is_file()
    ):
        # Its CMSD sections run everywhere; its Silverbox section where the data
        # are (and must be, under CI).
        monkeypatch.setenv("SILVERBOX_CSV", str(silverbox_path()))
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    nb = nbformat.read(path, as_version=4)
    nbclient.NotebookClient(nb, timeout=600, kernel_name="python3").execute(
        cwd=str(path.parent)
    )
    errors = [
        o for c in nb.cells for o in c.get("outputs", []) if o.output_type == "error"
    ]
    assert not errors


@pytest.mark.slow
def test_reproduce_quick_writes_data_figure_and_report(tmp_path):
    assert cli.main(["reproduce", "--out", str(tmp_path), "--quick"]) == 0
    report = json.loads((tmp_path / "report.json").read_text())
    assert set(report) >= {
        "experiment",
        "table2",
        "table3",
        "diagnostics",
        "K1",
        "K2",
        "closed_loop",
        "region_of_attraction",
        "output_feedback",
        "adaptive",
        "timings",
        "versions",
        "config",
    }
    assert report["diagnostics"]["printed"]["rank"] == 13
    assert report["K1"]["max_abs_error_vs_paper"] < 0.05
    assert report["K2"]["range_of_B0_residual"] < 1e-9
    printed = report["closed_loop"]["runs"]["printed K1"]
    assert printed["status"] == "success"
    assert abs(printed["max_abs_u"][0] - 5.83) < 0.01
    rows = {r["design"]: r for r in report["region_of_attraction"]["rows"]}
    assert len(rows) >= 3
    n_grid = report["region_of_attraction"]["grid"]["n"] ** 2
    assert all(sum(r["counts"].values()) == n_grid for r in rows.values())
    # Quick mode (7 x 7 grid, 10 s): the printed K1 still settles most of it.
    assert rows["printed K1"]["fraction"] >= 0.5
    of_rows = report["output_feedback"]["rows"]
    assert {(r["design"], r["feedback"]) for r in of_rows} == {
        (d, f)
        for d in ("printed K1", "degree-3 model: K1 + K2 + K3")
        for f in ("state", "output")
    }
    assert all(sum(r["counts"].values()) == 25 for r in of_rows)  # quick: 5 x 5
    ad = report["adaptive"]
    assert [(r["change"], r["controller"]) for r in ad["rows"]] == [
        (c, k)
        for c in ("m2 doubled", "k1 30 % weaker")
        for k in ("fixed", "oracle", "adaptive")
    ]
    assert all(sum(r["counts"].values()) == 8 for r in ad["rows"])  # quick: 8 each
    assert all(np.isfinite(r["mean_cost_after_change"]) for r in ad["rows"])
    assert len(ad["tuning"]["seeds"]) == 1 and "finding" in ad
    assert "Adaptive LQR" in (tmp_path / "report.md").read_text()
    assert set(report["table3"]) == {"printed", "table3"}
    md = (tmp_path / "report.md").read_text()
    assert "Table II" in md and "Table III" in md and "rank 13 of 19" in md
    assert "Region of attraction" in md and "K2 row" in md
    for fig in (
        "fig2_x1.png",
        "fig3_x2.png",
        "fig4_control.png",
        "fig5_closed_loop.png",
        "fig_region_of_attraction.png",
        "fig_output_feedback_roa.png",
        "fig_adaptive.png",
    ):
        assert (tmp_path / fig).read_bytes().startswith(b"\x89PNG")
    for convention in ("printed", "table3"):
        arrays, header = load_npz(tmp_path / f"paper_experiment_{convention}.npz")
        assert arrays["states"].shape == (501, 4)
        assert arrays["inputs"].shape == (500, 2)
        assert header["meta"]["convention"] == convention
        assert np.all(np.isfinite(arrays["states"]))
    png = (tmp_path / "fig_open_loop.png").read_bytes()
    assert png.startswith(b"\x89PNG") and len(png) > 10_000
    assert not list(tmp_path.glob(".*.tmp"))


def test_cli_user_errors_are_one_line_and_nonzero(tmp_path):
    a_file = tmp_path / "file.txt"
    a_file.write_text("x")
    proc = subprocess.run(
        [sys.executable, "-m", "jaxcmsd.cli", "reproduce", "--out", str(a_file)],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2
    assert (
        proc.stderr.strip()
        == f"jaxcmsd reproduce: error: --out {a_file}: exists and is not a folder"
    )
    proc = subprocess.run(
        [sys.executable, "-m", "jaxcmsd.cli", "reproduce"],
        capture_output=True,
        text=True,
    )
    assert (
        proc.returncode == 2
        and "--out" in proc.stderr
        and "Traceback" not in proc.stderr
    )


def test_npz_round_trip_is_exact_and_pickle_free(tmp_path):
    arrays = {"a": np.arange(6.0).reshape(2, 3), "b": np.array([1, 2], np.int32)}
    save_npz(tmp_path / "x.npz", arrays, meta={"note": "hi"})
    back, header = load_npz(tmp_path / "x.npz")
    for k in arrays:
        np.testing.assert_array_equal(back[k], arrays[k])
        assert back[k].dtype == arrays[k].dtype
    assert header["meta"] == {"note": "hi"} and "version" in header
    np.savez(tmp_path / "foreign.npz", a=np.zeros(2))
    with pytest.raises(ValueError, match="not a jaxcmsd file"):
        load_npz(tmp_path / "foreign.npz")
    (tmp_path / "broken.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="not a readable"):
        load_npz(tmp_path / "broken.npz")


def test_json_refuses_nan(tmp_path):
    with pytest.raises(ValueError):
        save_json(tmp_path / "r.json", {"x": float("nan")})
    save_json(tmp_path / "r.json", {"x": [1.5, 2]})
    assert json.loads((tmp_path / "r.json").read_text()) == {"x": [1.5, 2]}


def test_interrupted_write_leaves_the_old_file_and_no_partial_one(tmp_path):
    target = tmp_path / "data.npz"
    save_npz(target, {"a": np.ones(3)})

    def crash(f):
        f.write(b"half of a file")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        atomic_write(target, crash)
    np.testing.assert_array_equal(load_npz(target)[0]["a"], np.ones(3))
    assert [p.name for p in tmp_path.iterdir()] == ["data.npz"]


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_matches_its_source(path):
    nbformat = pytest.importorskip("nbformat")
    sys.path.insert(0, str(ROOT / "tools"))
    from make_notebooks import cells_of

    src = ROOT / "notebooks" / "src" / f"{path.stem}.py"
    want = [c.source for c in cells_of(src.read_text())]
    got = [c.source for c in nbformat.read(path, as_version=4).cells]
    assert got == want, "regenerate with: python tools/make_notebooks.py --execute"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_is_committed_with_its_outputs(path):
    # The docs render the committed notebooks as they are (mkdocs-jupyter, execute:
    # false): each must have been run in full, in order, without an error, and show
    # its plots. `python tools/make_notebooks.py --execute` writes them so.
    cells = json.loads(path.read_text())["cells"]
    code = [c for c in cells if c["cell_type"] == "code"]
    counts = [c.get("execution_count") for c in code]
    assert counts == list(range(1, len(code) + 1)), (
        "not executed in full: regenerate with python tools/make_notebooks.py --execute"
    )
    outputs = [o for c in code for o in c.get("outputs", [])]
    assert not [o for o in outputs if o["output_type"] == "error"]
    assert any("image/png" in o.get("data", {}) for o in outputs), "no plot"
    assert not any("execution" in c.get("metadata", {}) for c in code)  # timestamps
