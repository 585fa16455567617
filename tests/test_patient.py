"""Patients of several sources: manifests (written by write_manifest, read by load_patient),
single files, flow from Doppler velocity, WFDB sources with annotations."""

import tomllib

import numpy as np
import pytest

from cvsjax.io.data import DataError, write_csv
from cvsjax.io.patient import load_patient, patient_from_files, write_manifest

KPA = 7.500616827  # mmHg per kPa


def _catheter(folder, fs=500.0, n=1000):
    t = np.arange(n) / fs
    p_lv = 60.0 + 50.0 * np.sin(2 * np.pi * 1.25 * t)
    p_ao = 90.0 + 10.0 * np.cos(2 * np.pi * 1.25 * t)
    write_csv(folder / "cath.csv", t, {"P_lv": p_lv, "P_ao": p_ao}, units={"P_lv": "kPa"},
              ecg=np.sin(2 * np.pi * 1.25 * t) ** 15)  # fmt: skip
    return t, p_lv, p_ao


def _echo(folder, n=150):
    """v_mt at 150 Hz [cm/s, written in m/s]; A_mt every 5th row from row 2 to row 137."""
    t = 0.013 + np.arange(n) / 150.0
    v = 40.0 + 30.0 * np.sin(2 * np.pi * t)
    a = np.full(n, np.nan)
    rows = np.arange(2, 140, 5)
    a[rows] = 2.0 + 0.5 * np.cos(2 * np.pi * t[rows])
    write_csv(folder / "echo.csv", t, {"v_mt": v, "A_mt": a}, units={"v_mt": "m/s"})
    return t, v, a, rows


DOC = {
    "patient": {"beats": "ensemble", "reference": "catheter",
                "scalars": {"EF": 0.52, "E_over_A": 1.4, "HR": 75.0},
                "scalar_sigma": {"EF": 0.03}},
    "source": [
        {"name": "catheter", "file": "cath.csv", "noise": {"P_lv": 0.2}, "weights": {"P_ao": 2.0},
         "baseline": {"P_lv": "drift", "P_ao": "offset"}, "clock_offset": 0.0,
         "fit_offset": False, "beat_signal": "P_lv"},
        {"name": "echo", "file": "echo.csv", "flow_area": "A_mt", "noise": {"v_mt": 0.05},
         "clock_offset": -1.5, "baseline": {"Q_mt": "offset"}},
    ],
}  # fmt: skip


def test_manifest_round_trip_and_flow_from_velocity(tmp_path):
    t, p_lv, p_ao = _catheter(tmp_path)
    te, v, a, rows = _echo(tmp_path)
    write_manifest(tmp_path / "p.toml", DOC)
    assert tomllib.loads((tmp_path / "p.toml").read_text()) == DOC
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cath.csv", "echo.csv", "p.toml"]
    patient = load_patient(tmp_path / "p.toml")
    assert patient.beats == "ensemble" and patient.reference == "catheter"
    assert patient.scalars == {"EF": 0.52, "E_over_A": 1.4, "HR": 75.0}
    assert patient.scalar_sigma == {"EF": 0.03}
    cath, echo = patient.sources
    assert (cath.name, echo.name) == ("catheter", "echo")
    assert patient.signal_names == ("P_lv", "P_ao", "Q_mt", "A_mt")
    assert cath.baseline == {"P_lv": "drift", "P_ao": "offset"} and echo.baseline == {
        "Q_mt": "offset"
    }
    assert (cath.clock_offset, cath.fit_offset, cath.beat_signal) == (0.0, False, "P_lv")
    assert (echo.clock_offset, echo.fit_offset, echo.annotations) == (-1.5, True, None)
    np.testing.assert_allclose(cath.data.signals["P_lv"], p_lv, rtol=1e-9)
    assert cath.data.noise == pytest.approx({"P_lv": 0.2 * KPA})  # std in the column's unit
    assert cath.data.weights == {"P_ao": 2.0} and cath.data.ecg is not None
    q = echo.data.signals["Q_mt"]
    assert echo.data.units["Q_mt"] == "ml/s" and "v_mt" not in echo.data.signals
    np.testing.assert_allclose(q[rows], v[rows] * a[rows], rtol=1e-9)  # measured frames
    mid = rows[3] + 2  # 2/5 of the way from frame 3 to frame 4
    area = a[rows[3]] + 0.4 * (a[rows[4]] - a[rows[3]])
    np.testing.assert_allclose(q[mid], v[mid] * area, rtol=1e-9)
    assert np.all(np.isnan(q[: rows[0]])) and np.all(np.isnan(q[rows[-1] + 1 :]))
    assert np.isfinite(q[rows[0] : rows[-1] + 1]).all()
    noise_v = 0.05 * 100.0  # m/s -> cm/s
    assert echo.data.noise == pytest.approx({"Q_mt": noise_v * np.median(a[rows])})


def test_flow_from_a_fixed_area_and_defaults(tmp_path):
    _catheter(tmp_path)
    te, v, a, rows = _echo(tmp_path)
    doc = {"source": [{"file": "echo.csv", "flow_area": 3.5}]}
    write_manifest(tmp_path / "p.toml", doc)
    patient = load_patient(tmp_path / "p.toml")
    (echo,) = patient.sources
    assert echo.name == "echo" and patient.beats == "auto" and patient.reference is None
    assert echo.clock_offset is None and echo.fit_offset and echo.baseline == {}
    np.testing.assert_allclose(echo.data.signals["Q_mt"], v * 3.5, rtol=1e-9)


def test_single_files_and_several(tmp_path):
    t, p_lv, p_ao = _catheter(tmp_path)
    _echo(tmp_path)
    (tmp_path / "cath.json").write_text('{"scalars": {"HR": 75}}')
    one = load_patient(tmp_path / "cath.csv")
    assert [s.name for s in one.sources] == ["cath"] and one.scalars == {"HR": 75.0}
    np.testing.assert_allclose(one.sources[0].data.signals["P_ao"], p_ao, rtol=1e-9)
    both = patient_from_files([tmp_path / "cath.csv", tmp_path / "echo.csv"])
    assert both.signal_names == ("P_lv", "P_ao", "v_mt", "A_mt")
    write_csv(tmp_path / "other.csv", t, {"P_ao": p_ao})
    with pytest.raises(DataError, match="signal 'P_ao' is in source 'cath' and in source 'other'"):
        patient_from_files([tmp_path / "cath.csv", tmp_path / "other.csv"])


def test_wfdb_source_with_annotations(tmp_path):
    wfdb = pytest.importorskip("wfdb")
    fs, n = 250.0, 500
    t = np.arange(n) / fs
    p = np.column_stack([60 + 50 * np.sin(2 * np.pi * t), 0.5 * np.cos(2 * np.pi * t)])
    wfdb.wrsamp("cath", fs=fs, units=["mmHg", "mV"], sig_name=["Pressure", "MLII"], p_signal=p,
                fmt=["16", "16"], adc_gain=[100.0, 1000.0], baseline=[0, 0],
                write_dir=str(tmp_path))  # fmt: skip
    wfdb.wrann("cath", "atr", np.array([50, 300]), symbol=["N", "N"], fs=fs,
               write_dir=str(tmp_path))  # fmt: skip
    doc = {"source": [{"name": "cath", "file": "cath.hea", "columns": {"Pressure": "P_lv"},
                       "annotations": "cath.atr"}]}  # fmt: skip
    write_manifest(tmp_path / "p.toml", doc)
    (src,) = load_patient(tmp_path / "p.toml").sources
    np.testing.assert_allclose(src.data.signals["P_lv"], p[:, 0], atol=0.5 / 100.0)
    np.testing.assert_allclose(src.data.ecg, p[:, 1], atol=0.5 / 1000.0)
    np.testing.assert_allclose(src.annotations.times, [50 / fs, 300 / fs])
    assert src.annotations.symbols == ("N", "N")
    with pytest.raises(DataError, match="no channel maps.*Pressure, MLII"):
        load_patient(tmp_path / "cath.hea")  # 'Pressure' is no alias: only the ECG maps


def test_write_manifest_refuses_what_toml_cannot_hold(tmp_path):
    for bad in ({"patient": {"scalars": {"EF": float("nan")}}}, {"source": [{"file": None}]}):
        with pytest.raises(DataError, match="p.toml: cannot write the manifest"):
            write_manifest(tmp_path / "p.toml", bad)
    assert list(tmp_path.iterdir()) == []
    odd = {"patient": {"beats": 'a "quoted"\\ \u0001 word'}, "source": [{"file": "x y.csv"}]}
    write_manifest(tmp_path / "p.toml", odd)
    assert tomllib.loads((tmp_path / "p.toml").read_text()) == odd
