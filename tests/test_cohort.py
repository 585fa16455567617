"""Cohorts: vmapped results against a loop, statuses, sharding, sweep configs, kill/resume."""

import json
import math
import os
import signal
import subprocess
import sys
import time

import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest

import cvsjax
from cvsjax.model.layout import layout_of
from identification.studies import cohort
from identification.studies.cohort import ConfigError, Distribution

MEMBERS = pd.DataFrame(
    {"Ks": [0.04, 0.06, 0.05, 0.045], "Ees_lvf": [1.3, 1.6, 1.44, 1.2],
     "dc": [0.1, 0.3, -0.2, 0.2], "HR": [60.0, 70.0, 60.0, 160.0]}
)  # fmt: skip
# member 2 has an invalid dc; member 3 (160 bpm) does not steady at rtol 1e-5 and runs again,
# and its steady beat has a negative vena cava volume (nonphysical)
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPT = """
import sys, pandas as pd, cvsjax
from identification.studies import cohort
import jax
members = pd.read_csv(sys.argv[1])
df = cohort.simulate_cohort(cvsjax.preset("imi"), members, chunk_size=4, progress=False,
                            solver=cohort.cohort_solver(integrator="rodas4"))
df.to_csv(sys.argv[2], index=False)
print(jax.device_count())
"""


@pytest.fixture(scope="module")
def imi_cohort():
    """The members on the XLA Rodas4 (the tests below compare the native cohort with it)."""
    return cohort.simulate_cohort(cvsjax.preset("imi"), MEMBERS, chunk_size=4, progress=False,
                                  solver=cohort.cohort_solver(integrator="rodas4"))  # fmt: skip


def test_cohort_equals_a_loop_of_simulate(imi_cohort):
    base = cvsjax.preset("imi")
    assert list(imi_cohort["member"]) == [0, 1, 2, 3]
    for i, rtol, status in ((0, cohort.COHORT_RTOL, "converged"),
                            (1, cohort.COHORT_RTOL, "converged"),
                            (3, cohort.RETRY_RTOL, "nonphysical")):  # fmt: skip
        row = imi_cohort.iloc[i]
        assert row["status"] == status
        params = cvsjax.with_values(base, **MEMBERS.iloc[i].to_dict())
        sol = cvsjax.simulate(params, solver=cvsjax.Rodas4(rtol=rtol, atol=rtol))  # Smith's start
        assert sol.result == status
        expected = cvsjax.metrics(sol)
        for name in cohort.COHORT_METRICS:
            if name.startswith("t_"):  # located on the sampled beat: 1 ms grid at 60 bpm
                assert abs(row[name] - expected[name]) < 1e-4, name
            else:
                assert row[name] == pytest.approx(expected[name], rel=1e-5), name
        assert row["Ks"] == MEMBERS.iloc[i]["Ks"]


def test_a_native_cohort_is_the_xla_one(imi_cohort):
    """The same members on `NativeRodas4` (lanes of one callback per beat, converged ones
    answered from memory): the same statuses (the invalid member, the retried nonphysical
    one included) and the same metrics to the integrators' tolerance."""
    pytest.importorskip("numba")
    native = cohort.simulate_cohort(cvsjax.preset("imi"), MEMBERS, chunk_size=4, progress=False,
                                    solver=cohort.cohort_solver(integrator="native"))  # fmt: skip
    assert list(native["status"]) == list(imi_cohort["status"])
    # the Anderson loop stops at the first beat that changes by < tol: round-off moves it
    # by a beat or so (measured 10 against 11, 30 against 33 for the retried member)
    beats, beats_xla = native["beats"].to_numpy(), imi_cohort["beats"].to_numpy()
    assert np.all(np.abs(beats - beats_xla) <= np.maximum(1, 0.15 * beats_xla)), (beats, beats_xla)
    for name in cohort.COHORT_METRICS:
        a, b = native[name].to_numpy(), imi_cohort[name].to_numpy()
        tol = 1e-4 if name.startswith("t_") else 1e-5 * np.abs(b)
        assert np.all((np.abs(a - b) <= tol) | (np.isnan(a) & np.isnan(b))), name


def test_members_start_from_the_base_moved_along_its_slope():
    """The base's steady state moved along its slope (a secant over the members' spread)
    starts each member's volumes, the beat map's slow coordinates, several times nearer
    their steady state than `warm_start` does (flows at the beat's start settle within a
    beat either way)."""
    base = cvsjax.preset("imi")
    members = pd.DataFrame({"Ks": [0.04, 0.06, 0.05], "Ees_lvf": [1.3, 1.6, 1.5]})
    names, values = tuple(members.columns), members.to_numpy()
    solver = cohort.cohort_solver()
    ref = cohort._reference(base, names, values, cvsjax.Smoothing(), solver, 1e-6, 60, 1001, 4,
                            4, cohort._mesh())  # fmt: skip
    assert bool(ref.predict)
    volumes = list(layout_of(base).volume_idx)
    for row in values:
        p = cvsjax.with_values(base, **dict(zip(names, row)))
        star = np.asarray(cvsjax.simulate(p, solver=solver, y0=ref.y, tol=1e-8).y_start)

        def off(y):
            return float(np.max(np.abs(np.asarray(y) - star)[volumes]))  # ml

        predicted = off(cohort.predicted_start(ref, base, p, jnp.asarray(row)))
        warm = off(cohort.warm_start(ref.y, base, p))
        assert predicted < 0.3 * warm, (predicted, warm)


REFILL_MEMBERS = pd.DataFrame(
    {"Ks": [0.04, 0.06, 0.05, 0.045, 0.055, 0.035, 0.065], "Ees_lvf": [1.3, 1.6, 1.44, 1.2, 1.5,
     1.35, 1.55], "dc": [0.1, 0.3, 0.2, 0.05, 0.15, 0.25, 0.12]}
)  # fmt: skip


def test_a_stopped_members_lane_takes_the_next_waiting_member():
    """Lane refill: 7 members through 2 lanes of one loop are each what they are with a lane
    of their own (a chunk of 7 lanes, no refill): a member's beats do not depend on its lane
    (native lanes are integrated one by one, so bit for bit). The measured utilisation is the
    beats over the lane-beats of the loops: without refill each chunk runs as long as its
    slowest member; with 2 lanes the loop runs at least sum(beats) / 2 iterations, and no
    more than that plus the slowest member's beats."""
    pytest.importorskip("numba")
    base, solver = cvsjax.preset("imi"), cohort.cohort_solver(integrator="native")
    own = cohort.simulate_cohort(base, REFILL_MEMBERS, chunk_size=7, lanes=7, progress=False,
                                 solver=solver)  # fmt: skip
    shared = cohort.simulate_cohort(base, REFILL_MEMBERS, chunk_size=7, lanes=2, progress=False,
                                    solver=solver)  # fmt: skip
    assert (own["status"] == "converged").all()
    pd.testing.assert_frame_equal(shared, own)
    beats = own["beats"].to_numpy()
    assert own.attrs["lane_utilisation"] == beats.sum() / (7 * beats.max())
    iterations = beats.sum() / (2 * shared.attrs["lane_utilisation"])
    assert beats.sum() / 2 <= iterations <= beats.sum() / 2 + beats.max(), iterations
    assert shared.attrs["lane_utilisation"] > own.attrs["lane_utilisation"]


def test_a_member_not_steady_at_the_cohort_tolerance_runs_again(imi_cohort):
    slow = imi_cohort.iloc[3]
    assert f"run again at rtol {cohort.RETRY_RTOL:g}" in slow["detail"]
    assert "V_vc = -" in slow["detail"]  # and why it is nonphysical
    assert slow["beats"] > cohort.FIRST_PASS_BEATS  # both runs counted
    assert "run again" not in imi_cohort.iloc[0]["detail"]
    assert imi_cohort.iloc[0]["beats"] <= cohort.FIRST_PASS_BEATS


def test_invalid_member_is_marked_and_the_rest_go_on(imi_cohort):
    bad = imi_cohort.iloc[2]
    assert bad["status"] == "invalid_parameters"
    assert "dc" in bad["detail"] and "-0.2" in bad["detail"]
    assert all(math.isnan(bad[m]) for m in cohort.COHORT_METRICS)
    good = imi_cohort[imi_cohort["status"] != "invalid_parameters"]
    assert list(good["status"]) == ["converged", "converged", "nonphysical"]
    assert np.isfinite(good[list(cohort.COHORT_METRICS)].to_numpy(float)).all()


def test_solver_failure_is_marked_not_nan():
    # 900 steps per beat at rtol 1e-6: too few at 60 bpm (~950 needed), enough at 130 bpm
    members = pd.DataFrame({"HR": [60.0, 130.0]})
    solver = cvsjax.Rodas4(rtol=1e-6, atol=1e-6, max_steps=900)
    df = cohort.simulate_cohort(cvsjax.preset("imi"), members, solver=solver, progress=False)
    assert list(df["status"]) == ["solver_failure", "converged"]
    assert df.loc[0, "detail"] and np.isnan(df.loc[0, "EF"])
    assert np.isfinite(df.loc[1, list(cohort.COHORT_METRICS)].to_numpy(float)).all()


def test_a_negative_volume_is_marked_nonphysical():
    """The property tests' find (test_properties.py): Smith's model at 62.5 % of the blood
    volume and 75 % of R_tc steadies with a negative vena cava volume."""
    base = cvsjax.preset("smith2004")
    members = pd.DataFrame({"V_total": [0.625 * float(base.V_total), float(base.V_total)],
                            "R_tc": [0.75 * float(base.R_tc), float(base.R_tc)]})  # fmt: skip
    df = cohort.simulate_cohort(base, members, progress=False)
    assert list(df["status"]) == ["nonphysical", "converged"]
    assert df.loc[0, "detail"].startswith("V_vc = -")
    assert "<= 0" not in df.loc[1, "detail"]


def test_two_host_devices_give_the_one_device_results(imi_cohort, tmp_path):
    members_csv, out = tmp_path / "members.csv", tmp_path / "two.csv"
    MEMBERS.to_csv(members_csv, index=False)
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    run = subprocess.run(
        [sys.executable, "-c", SCRIPT, str(members_csv), str(out)],
        env=env, cwd=ROOT, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr[-2000:]
    assert run.stdout.strip().splitlines()[-1] == "2"  # really sharded over two devices
    two = pd.read_csv(out, keep_default_na=False, na_values=[""])
    assert list(two["status"]) == list(imi_cohort["status"])
    # Not bitwise: XLA vectorises a 2-lane and a 4-lane batch differently (1e-8 measured),
    # and the Anderson iteration carries roundoff; far below the steady-state tolerance.
    # A member whose change lands near the tolerance may so stop a beat earlier or later
    # (seen: 10 against 11 beats; 47 against 49 for the slowly converging 160 bpm member).
    assert (abs(two["beats"] - imi_cohort["beats"]) <= 3).all()
    for name in cohort.COHORT_METRICS:  # event times: located on the sampled beat
        tols = dict(rtol=0, atol=1e-4) if name.startswith("t_") else dict(rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(two[name], imi_cohort[name], err_msg=name, **tols)


PROCESS = """
import sys, jax
jax.config.update("jax_cpu_collectives_implementation", "gloo")
jax.distributed.initialize(sys.argv[1], num_processes=2, process_id=int(sys.argv[2]))
from cvsjax.cli import main
sys.exit(main(["sweep", *sys.argv[3:]]))
"""
TWO_PROCESSES = """preset = "imi"
n = 4
seed = 3
chunk_size = {chunk}
max_beats = 30
[parameters]
Ks = {{ dist = "uniform", low = 0.035, high = 0.065 }}
Ees_lvf = {{ dist = "normal", mean = 1.44, std = 0.15 }}
"""


def _two_processes(config, outs, *extra):
    """Start `cvsjax sweep` in two processes of a loopback `jax.distributed` (Gloo on CPU)."""
    import socket

    with socket.socket() as s:  # a free port for the coordinator
        s.bind(("127.0.0.1", 0))
        address = f"127.0.0.1:{s.getsockname()[1]}"
    procs = [subprocess.Popen([sys.executable, "-c", PROCESS, address, str(i), str(config),
                               "--out", str(outs[i]), *extra], cwd=ROOT, text=True,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE)
             for i in (0, 1)]  # fmt: skip
    return procs


def _wait(procs):
    try:
        done = [p.communicate(timeout=600) for p in procs]
    finally:
        for p in procs:  # a process left alone would wait for its peer until JAX's timeout
            p.kill()
    for p, (_, err) in zip(procs, done):
        assert p.returncode == 0, err[-2000:]


@pytest.mark.slow
def test_two_processes_give_the_one_process_cohort(tmp_path):
    """A real multi-process sweep: two `jax.distributed` processes on this machine, each
    solving half of every chunk's lanes; process 0 alone writes, and tells process 1 (whose
    `--out` is another, unshared directory) which chunks a `--resume` skips.

    The one-process run uses chunk_size 1, the lanes per call of each of the two processes
    (2 per chunk, split 1 + 1): each lane runs the same compiled program, so the tables are
    byte-identical. Against one process at the same chunk_size 2 (2-lane calls) the numbers
    differ in the last digits, as batch widths do (docs/numerics.md section 8): measured,
    same statuses and beats, metrics within 6e-6 relative (Q_mt_peak; the rest 1e-7),
    event times within 7e-5 s."""
    two_config, one_config = tmp_path / "two.toml", tmp_path / "one.toml"
    two_config.write_text(TWO_PROCESSES.format(chunk=2))
    one_config.write_text(TWO_PROCESSES.format(chunk=1))
    outs = tmp_path / "out0", tmp_path / "out1"
    procs = _two_processes(two_config, outs)
    one = cohort.run_sweep(one_config, tmp_path / "one", progress=False)  # meanwhile
    _wait(procs)
    assert not outs[1].exists()  # process 1 writes nothing
    assert len(one) == 4 and (one["status"] == "converged").all()
    expected = (tmp_path / "one" / "cohort.csv").read_bytes()
    assert (outs[0] / "cohort.csv").read_bytes() == expected
    assert sorted(os.listdir(outs[0] / cohort.CHUNK_DIR)) == ["chunk_00000.csv",
                                                              "chunk_00001.csv"]  # fmt: skip
    # a killed run's files: chunk 0 saved on process 0's side only
    (outs[0] / cohort.CHUNK_DIR / "chunk_00001.csv").unlink()
    (outs[0] / "cohort.csv").unlink()
    _wait(_two_processes(two_config, outs, "--resume"))
    assert (outs[0] / "cohort.csv").read_bytes() == expected
    assert not outs[1].exists()


# --- sweep configs ----------------------------------------------------------------------

GOOD = """preset = "imi"
n = 6
seed = 3
chunk_size = 2
[parameters]
Ks = { dist = "uniform", low = 0.035, high = 0.065 }
Ees_lvf = { dist = "normal", mean = 1.44, std = 0.15 }
dc = { dist = "loguniform", low = 0.05, high = 0.4 }
"""


def _write(tmp_path, text, name="sweep.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_config_samples_its_distributions(tmp_path):
    config = cohort.load_sweep_config(_write(tmp_path, GOOD))
    members = config.members()
    assert list(members.columns) == ["Ks", "Ees_lvf", "dc"] and len(members) == 6
    assert members["Ks"].between(0.035, 0.065).all() and members["dc"].between(0.05, 0.4).all()
    again = cohort.load_sweep_config(_write(tmp_path, GOOD, "copy.toml")).members()
    pd.testing.assert_frame_equal(members, again)  # same seed, same cohort


@pytest.mark.parametrize(
    "spec, check",
    [
        ({"dist": "uniform", "low": 2.0, "high": 4.0}, lambda x: (np.mean(x), 3.0, 0.02)),
        ({"dist": "loguniform", "low": 1.0, "high": 100.0},
         lambda x: (np.mean(np.log10(x)), 1.0, 0.02)),
        ({"dist": "normal", "mean": 1.0, "std": 0.5}, lambda x: (np.std(x), 0.5, 0.01)),
        ({"dist": "normal", "mean": 1.0, "std": 0.5, "low": 0.8},
         lambda x: (float(np.min(x) >= 0.8), 1.0, 0)),
        ({"dist": "lognormal", "median": 2.0, "sigma": 0.3}, lambda x: (np.median(x), 2.0, 0.03)),
    ],
)  # fmt: skip
def test_distribution_inverse_cdfs(spec, check):
    x = Distribution.from_spec(spec, "test").ppf(cohort.unit_design(1, 20000, "sobol")[:, 0])
    value, expected, tol = check(x)
    assert abs(value - expected) <= tol


BAD_CONFIGS = [
    ("preset = 'imx'\nn = 4\n[parameters]\nKs = {dist='uniform', low=0.03, high=0.06}", "imx"),
    ("preset = 'imi'\n[parameters]\nKs = {dist='uniform', low=0.03, high=0.06}", "n "),
    ("preset = 'imi'\nn = 0\n[parameters]\nKs = {dist='uniform', low=0.03, high=0.06}", "n = 0"),
    ("preset = 'imi'\nn = 'ten'\n[parameters]\nKs = {dist='uniform', low=1, high=2}", "'ten'"),
    ("preset = 'imi'\nn = 4\n[parameters]\nKz = {dist='uniform', low=0.03, high=0.06}", "Kz"),
    ("preset = 'imi'\nn = 4\n[parameters]\nKs = {dist='unifrom', low=0.03, high=0.06}",
     "unifrom"),
    ("preset = 'imi'\nn = 4\n[parameters]\nKs = {dist='uniform', low=0.06, high=0.03}", "low"),
    ("preset = 'imi'\nn = 4\n[parameters]\nKs = {dist='uniform', low=0.03}", "high"),
    ("preset = 'imi'\nn = 4\n[parameters]\nKs = {dist='loguniform', low=0, high=1}", "low = 0"),
    ("preset = 'imi'\nn = 4\n[parameters]\nKs = {dist='normal', mean=1, std=-1}", "std"),
    ("preset = 'imi'\nn = 4\n[parameters]\nKs = {dist='uniform', low='a', high=1}", "'a'"),
    ("preset = 'imi'\nn = 4\n[parameters]\nKs = {dist='uniform', lo=0.03, high=1}", "'lo'"),
    ("preset = 'imi'\nn = 4\n[parameters]\nKs = 0.05", "0.05"),
    ("preset = 'imi'\nn = 4\n[parameters]\n", "[parameters]"),
    ("preset = 'imi'\nn = 4\nsed = 1\n[parameters]\nKs = {dist='uniform', low=1, high=2}",
     "sed"),
    ("preset = 'imi'\nn = 4\ndesign = 'grid'\n[parameters]\nKs = {dist='uniform', low=1, high=2}",
     "grid"),
    ("preset = 'imi'\nn = 4\n[parameters]\nKs = {dist='uniform', low=1, high=2}\n[set]\nHR = -5",
     "HR"),
    ("preset = 'imi'\nn = 4\n[parameters]\nKs = {dist='uniform', low=1, high=2}\n[set]\nHx = 5",
     "Hx"),
    ("preset = 'imi'\nn = = 4", "TOML"),
]  # fmt: skip


@pytest.mark.parametrize("text, named", BAD_CONFIGS)
def test_bad_config_names_the_problem(tmp_path, text, named):
    path = _write(tmp_path, text)
    with pytest.raises(ConfigError) as err:
        cohort.load_sweep_config(path)
    assert str(path) in str(err.value) and named in str(err.value)


def test_members_csv_errors_name_row_and_column(tmp_path):
    (tmp_path / "sets.csv").write_text("Ks,dc\n0.05,0.1\n0.04,abc\n")
    path = _write(tmp_path, "preset = 'imi'\nmembers = 'sets.csv'\n")
    with pytest.raises(ConfigError, match=r"column 'dc', row 3: 'abc'"):
        cohort.load_sweep_config(path).members()
    (tmp_path / "sets.csv").write_text("Ks,dx\n0.05,0.1\n")
    with pytest.raises(ConfigError, match=r"column 'dx': unknown parameter"):
        cohort.load_sweep_config(path).members()


def test_sweep_refuses_to_mix_runs(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / cohort.STATE_FILE).write_text(json.dumps({"config_sha256": "other"}))
    config = _write(tmp_path, GOOD)
    with pytest.raises(ConfigError, match="--resume"):
        cohort.run_sweep(config, out, progress=False)
    with pytest.raises(ConfigError, match="different sweep"):
        cohort.run_sweep(config, out, resume=True, progress=False)


def _sweep(config, out, *extra):
    cmd = [sys.executable, "-m", "cvsjax.cli", "sweep", str(config), "--out", str(out), *extra]
    return subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def test_sweep_killed_then_resumed_equals_an_uninterrupted_run(tmp_path):
    """The uninterrupted run starts once the killed one has saved a chunk, beside the
    resumed one: both then load the compiled sweep that the killed one exported, where two
    runs started together compiled it twice on the same cores."""
    config = _write(tmp_path, GOOD)  # 6 members, 3 chunks of 2
    killed_dir = tmp_path / "killed"
    killed = _sweep(config, killed_dir)
    first = killed_dir / cohort.CHUNK_DIR / "chunk_00000.csv"
    deadline = time.time() + 400
    while not first.exists() and killed.poll() is None and time.time() < deadline:
        time.sleep(0.02)
    killed.send_signal(signal.SIGKILL)
    killed.wait()
    saved = sorted(os.listdir(killed_dir / cohort.CHUNK_DIR))
    assert killed.returncode == -signal.SIGKILL and 1 <= len(saved) < 3, saved
    assert not (killed_dir / "cohort.csv").exists()
    whole = _sweep(config, tmp_path / "whole")
    resumed = _sweep(config, killed_dir, "--resume")
    for proc in (whole, resumed):
        _, err = proc.communicate(timeout=600)
        assert proc.returncode == 0, err.decode()[-2000:]
    a = (tmp_path / "whole" / "cohort.csv").read_bytes()
    b = (killed_dir / "cohort.csv").read_bytes()
    assert a == b
    table = pd.read_csv(killed_dir / "cohort.csv")
    assert list(table["member"]) == list(range(6)) and (table["status"] == "converged").all()
    assert (killed_dir / "cohort.png").stat().st_size > 10_000
