"""`mgncs region` on user model files (.npz, .mat, .json) and on the built-in case; bad input."""

import json

import numpy as np
import pytest
from scipy.io import savemat

from analysis.cli import main

A = np.array([[0.0, 1.0], [-2.0, -0.5]])
B = np.array([[0.0], [1.0]])
K = np.array([[1.0, 0.8]])


def _write(path, data):
    if path.suffix == ".npz":
        np.savez(path, **data)
    elif path.suffix == ".mat":
        savemat(path, data)
    else:
        path.write_text(json.dumps({k: np.asarray(v).tolist() for k, v in data.items()}))
    return path


@pytest.mark.parametrize("ext", [".npz", ".mat", ".json"])
def test_region_from_user_model_files(tmp_path, ext, capsys):
    from analysis.ncs import spectral_radius, transition_matrix_static

    f = _write(tmp_path / f"model{ext}", {"A": A, "B": B, "K": K})
    out = tmp_path / "out"
    assert main(["region", "--model", str(f), "--h", "0.1:1.5:8", "--tau", "0:0.6:7", "--out", str(out),
                 "--no-plot"]) == 0
    rows = np.loadtxt(out / "region.csv", delimiter=",", skiprows=1)
    assert (out / "region.csv").read_text().splitlines()[0] == "h_s,tau_s,rho,stable"
    assert rows.shape == (8 * 7, 4)
    for h, tau, rho, stable in rows[::5]:
        ref = spectral_radius(transition_matrix_static(A, B, K, h, tau))  # independent of the evaluator
        assert rho == pytest.approx(ref, rel=1e-9)
        assert stable == float(ref < 1)
    summary = json.loads((out / "summary.json").read_text())
    assert "h_max_at_tau0_s" in summary and "critical_point" in summary


BAD_MODELS = [
    ({"A": A, "B": B}, "K"),                                       # missing controller
    ({"A": A, "B": B, "K": np.ones((1, 3))}, "K has shape"),       # wrong shape
    ({"A": np.array([[np.nan, 1.0], [0.0, 1.0]]), "B": B, "K": K}, "A"),  # non-finite entry
]


@pytest.mark.parametrize("data, words", BAD_MODELS)
@pytest.mark.parametrize("ext", [".npz", ".json"])
def test_bad_model_files_are_refused(tmp_path, data, words, ext, capsys):
    f = _write(tmp_path / f"bad{ext}", data)
    assert main(["region", "--model", str(f), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert f.name in err and words in err
    assert not (tmp_path / "o" / "region.csv").exists()


@pytest.mark.parametrize("args, words", [
    (["--h=-0.1:1:5"], "START must be >= 0"),
    (["--h", "0.5:0.1:5"], "START < STOP"),
    (["--tau", "0:1"], "START:STOP:N"),
    (["--margin", "1.5"], "--margin"),
])
def test_bad_grid_arguments(tmp_path, args, words, capsys):
    f = _write(tmp_path / "m.npz", {"A": A, "B": B, "K": K})
    assert main(["region", "--model", str(f), "--out", str(tmp_path / "o"), *args]) == 2
    assert words in capsys.readouterr().err


def test_missing_model_file(tmp_path, capsys):
    assert main(["region", "--model", str(tmp_path / "nope.npz"), "--out", str(tmp_path / "o")]) == 2
    assert "nope.npz" in capsys.readouterr().err
