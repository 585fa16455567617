"""Write the presets' steady states, traces and metrics (both valve laws) to
tests/data/presets_before_the_family.json, the reference of tests/test_presets_unchanged.py.

That file holds the presets' steady states stored before the model family was added (this
script run at commit 40a4916); run on other code, it overwrites that reference."""

import json

import numpy as np

import cvsjax

out = {}
for name in cvsjax.PRESETS:
    p = cvsjax.preset(name)
    for law in ("smooth", "exact"):
        sol = cvsjax.simulate(p, valve_law=law, n_points=201)
        m = cvsjax.metrics(sol)
        out[f"{name}/{law}"] = {
            "result": sol.result,
            "beats": int(sol.beats),
            "y_start": np.asarray(sol.y_start).tolist(),
            "P_lv": np.asarray(sol["P_lv"]).tolist(),
            "Q_mt": np.asarray(sol["Q_mt"]).tolist(),
            "A_mt": np.asarray(sol["A_mt"]).tolist(),
            "metrics": {k: v for k, v in m.items() if k != "pv_corners"},
        }
        print(name, law, sol.result, int(sol.beats), m["SV"])
json.dump(out, open("tests/data/presets_before_the_family.json", "w"), indent=1)
