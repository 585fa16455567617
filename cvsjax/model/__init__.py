"""The model (docs/model.md): its options (`options`) and parameters (`parameters`: the
presets, the flat parameter tree), the state layout of a configuration (`layout`), the
chambers (`heart`) and valve laws (`valves`), the smooth surrogates of the switches
(`smoothing`), the right-hand side and the signals of a beat (`equations`), and the metrics
a beat's signals give (`metrics`). Nothing here integrates: that is `cvsjax.solve`."""

__all__ = ["equations", "heart", "layout", "metrics", "options", "parameters", "smoothing",
           "valves"]  # fmt: skip
