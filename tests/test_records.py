"""WFDB records and annotations, written by wfdb itself, read back in model units."""

import json

import numpy as np
import pytest

from cvsjax.io.data import DataError
from cvsjax.io.records import WFDB_ALIASES, load_wfdb, load_wfdb_annotations

wfdb = pytest.importorskip("wfdb")

FS = 250.0
GAINS = [200.0, 2000.0, 1000.0]  # adc units per mmHg, per kPa, per mV
KPA = 7.500616827  # mmHg per kPa (independent of cvsjax's table)


def _physical(n=500):
    """(n, 3) physical values: LVP [mmHg], ABP [kPa], ECG lead II [mV]."""
    t = np.arange(n) / FS
    lvp = 60.0 + 55.0 * np.sin(2 * np.pi * 1.2 * t)
    abp = 12.0 + 2.0 * np.cos(2 * np.pi * 1.2 * t)
    ecg = 0.8 * np.sin(2 * np.pi * 7.0 * t) ** 9
    return np.column_stack([lvp, abp, ecg])


def _write(tmp_path, p, names=("LVP", "ABP", "II"), units=("mmHg", "kPa", "mV"), gains=GAINS):
    wfdb.wrsamp("rec", fs=FS, units=list(units), sig_name=list(names), p_signal=p,
                fmt=["16"] * p.shape[1], adc_gain=gains[: p.shape[1]],
                baseline=[0] * p.shape[1], write_dir=str(tmp_path))  # fmt: skip
    return tmp_path / "rec"


def test_physical_values_units_and_times(tmp_path):
    p = _physical()
    rec = _write(tmp_path, p)
    for path in (rec, str(rec) + ".hea"):
        data = load_wfdb(path)
        assert data.names == ("P_lv", "P_ao")
        assert data.units == {"P_lv": "mmHg", "P_ao": "kPa"}
        np.testing.assert_allclose(data.t, np.arange(len(p)) / FS, rtol=0, atol=1e-15)
        np.testing.assert_allclose(data.signals["P_lv"], p[:, 0], rtol=0, atol=0.5 / GAINS[0])
        np.testing.assert_allclose(
            data.signals["P_ao"], p[:, 1] * KPA, rtol=0, atol=KPA * 0.5 / GAINS[1]
        )
        np.testing.assert_allclose(data.ecg, p[:, 2], rtol=0, atol=0.5 / GAINS[2])
    assert np.max(np.abs(data.signals["P_ao"] - p[:, 1] * KPA)) > 0  # quantised: not the float


def test_missing_samples_stay_nan_and_columns_override(tmp_path):
    p = _physical()
    p[10:15, 0] = np.nan
    rec = _write(tmp_path, p, names=("pressure 1", "ABP", "II"))
    data = load_wfdb(rec, columns={"pressure 1": "P_pu", "ABP": "P_pa"})
    assert data.names == ("P_pu", "P_pa")
    assert np.all(np.isnan(data.signals["P_pu"][10:15]))
    assert np.isfinite(data.signals["P_pu"]).sum() == len(p) - 5
    assert load_wfdb(rec).names == ("P_ao",)  # 'pressure 1' is not an alias: ignored


def test_sidecar_beside_the_record(tmp_path):
    rec = _write(tmp_path, _physical())
    (tmp_path / "rec.json").write_text(json.dumps({"noise": {"P_ao": 0.2}, "scalars": {"HR": 72}}))
    data = load_wfdb(rec)
    assert data.noise == pytest.approx({"P_ao": 0.2 * KPA}) and data.scalars == {"HR": 72.0}


def test_annotations(tmp_path):
    rec = _write(tmp_path, _physical())
    samples = np.array([12, 220, 431])
    wfdb.wrann("rec", "atr", samples, symbol=["N", "V", "N"], fs=FS, write_dir=str(tmp_path))
    ann = load_wfdb_annotations(rec)
    np.testing.assert_allclose(ann.times, samples / FS, rtol=1e-15)
    assert ann.symbols == ("N", "V", "N") and ann.path.endswith("rec.atr")
    wfdb.wrann("rec", "qrs", samples[:2], symbol=["N", "N"], write_dir=str(tmp_path))  # no fs
    np.testing.assert_allclose(load_wfdb_annotations(rec, "qrs").times, samples[:2] / FS)


def test_aliases_document_the_catheter_channels():
    assert WFDB_ALIASES["LVP"] == "P_lv" and WFDB_ALIASES["ART"] == "P_ao"
    assert WFDB_ALIASES["MLII"] == "ECG" and WFDB_ALIASES["PCWP"] == "P_pu"


@pytest.mark.parametrize(
    "names, units, columns, fragments",
    [
        (("LVP", "ABP"), ("NU", "kPa"), None,
         ["rec", "signal 'LVP' (channel 1) has no units", "expected one of mmHg, kPa, Pa"]),
        (("LVP", "ABP"), ("mmHg", "psi"), None,
         ["rec", "signal 'ABP' (channel 2)", "'psi' is an unknown unit", "mmHg, kPa, Pa"]),
        (("LVP", "ABP"), ("mV", "kPa"), None,
         ["signal 'LVP' (channel 1)", "'mV' is a voltage unit, not a pressure one"]),
        (("FOO", "BAR"), ("mmHg", "kPa"), None,
         ["no channel maps", "FOO, BAR", "LVP->P_lv", "columns="]),
        (("ABP", "ART"), ("kPa", "kPa"), None,
         ["signal 'ART' (channel 2)", "'ABP' (channel 1)", "both map to 'P_ao'"]),
        (("LVP", "ABP"), ("mmHg", "kPa"), {"LPV": "P_lv"},
         ["'LPV'", "no such channel", "LVP, ABP"]),
        (("LVP", "ABP"), ("mmHg", "kPa"), {"LVP": "P_lvv"}, ["'P_lvv'", "not a signal"]),
    ],
    ids=["no-units", "unknown-unit", "wrong-kind", "nothing-mapped", "two-for-one",
         "columns-unknown-channel", "columns-unknown-signal"],
)  # fmt: skip
def test_errors(tmp_path, names, units, columns, fragments):
    rec = _write(tmp_path, _physical()[:, :2], names=names, units=units)
    with pytest.raises(DataError) as info:
        load_wfdb(rec, columns=columns)
    for fragment in fragments:
        assert fragment in str(info.value), str(info.value)


def test_range_and_missing_files(tmp_path):
    p = _physical()
    p[100, 0] = 150.0  # fine
    p[101, 0] = 160.0
    p[:, 0] *= 3.0  # up to 480 mmHg: not a heart's
    with pytest.raises(DataError, match=r"signal 'LVP' \(channel 1\) sample \d+ .*400 mmHg"):
        load_wfdb(_write(tmp_path, p, gains=[20.0, 2000.0, 1000.0]))
    with pytest.raises(DataError, match=r"nope\.hea: WFDB header does not exist"):
        load_wfdb(tmp_path / "nope")
    with pytest.raises(DataError, match=r"rec\.atr: WFDB annotation file does not exist"):
        load_wfdb_annotations(tmp_path / "rec")
    (tmp_path / "rec.dat").unlink()
    with pytest.raises(DataError, match=r"rec: not a readable WFDB record"):
        load_wfdb(tmp_path / "rec")


def test_without_wfdb_the_message_says_how_to_install(tmp_path, monkeypatch):
    rec = _write(tmp_path, _physical())
    monkeypatch.setitem(__import__("sys").modules, "wfdb", None)  # import wfdb -> ImportError
    with pytest.raises(
        DataError, match=r'rec: reading WFDB records needs .*pip install -e "\.\[wfdb\]"'
    ):
        load_wfdb(rec)
