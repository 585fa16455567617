"""Parameter distributions of sweep configurations and posterior priors: one vocabulary
(uniform, loguniform, normal, lognormal), sampled by inverse CDF (`Distribution.ppf`) and
evaluated as log densities (`Distribution.log_pdf`, differentiable in JAX)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping

import jax.numpy as jnp
import numpy as np

from cvsjax.model.parameters import suggest


class ConfigError(ValueError):
    """A sweep configuration that cannot be run; the message names file, key and value."""


@dataclasses.dataclass(frozen=True)
class Distribution:
    """A parameter's distribution, sampled by its inverse CDF from unit-cube points.

    `kind`: "uniform" (low, high), "loguniform" (low > 0, high), "normal" (mean, std,
    optionally truncated to [low, high]) or "lognormal" (median, sigma of log).
    """

    kind: str
    args: tuple[tuple[str, float], ...]

    KINDS = {
        "uniform": (("low", "high"), ()),
        "loguniform": (("low", "high"), ()),
        "normal": (("mean", "std"), ("low", "high")),
        "lognormal": (("median", "sigma"), ()),
    }

    @classmethod
    def from_spec(cls, spec, where: str) -> Distribution:
        """Build from a TOML table such as {dist = "uniform", low = 1, high = 2}."""
        if not isinstance(spec, Mapping):
            raise ConfigError(f"{where}: expected a table such as {{ dist = \"uniform\", "
                              f"low = 1.0, high = 2.0 }}, got {spec!r}")  # fmt: skip
        kind = spec.get("dist")
        if kind not in cls.KINDS:
            raise ConfigError(
                f"{where}: dist = {kind!r}{suggest(str(kind), cls.KINDS)}: expected one of "
                f"{', '.join(cls.KINDS)}"
            )
        required, optional = cls.KINDS[kind]
        args = {}
        for key, value in spec.items():
            if key == "dist":
                continue
            if key not in required + optional:
                raise ConfigError(f"{where}: unknown key {key!r} for dist = {kind!r}; "
                                  f"expected {', '.join(required + optional)}")  # fmt: skip
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ConfigError(f"{where}: {key} = {value!r}: expected a number")
            if not math.isfinite(value):
                raise ConfigError(f"{where}: {key} = {value!r}: expected a finite number")
            args[key] = float(value)
        for key in required:
            if key not in args:
                raise ConfigError(f"{where}: dist = {kind!r} needs {key}")
        lo, hi = args.get("low", -math.inf), args.get("high", math.inf)
        if "low" in args and "high" in args and not lo < hi:
            raise ConfigError(f"{where}: low = {lo:g} must be below high = {hi:g}")
        if kind == "loguniform" and lo <= 0:
            raise ConfigError(f"{where}: loguniform low = {lo:g}: expected > 0")
        for key in ("std", "sigma", "median"):
            if key in args and args[key] <= 0:
                raise ConfigError(f"{where}: {key} = {args[key]:g}: expected > 0")
        return cls(kind, tuple(sorted(args.items())))

    def ppf(self, u):
        """Values at unit-cube coordinates `u` (inverse CDF)."""
        from scipy import stats

        a = dict(self.args)
        u = np.asarray(u, float)
        if self.kind == "uniform":
            return a["low"] + u * (a["high"] - a["low"])
        if self.kind == "loguniform":
            return np.exp(np.log(a["low"]) + u * (np.log(a["high"]) - np.log(a["low"])))
        if self.kind == "lognormal":
            return a["median"] * np.exp(a["sigma"] * stats.norm.ppf(u))
        lo = (a.get("low", -np.inf) - a["mean"]) / a["std"]
        hi = (a.get("high", np.inf) - a["mean"]) / a["std"]
        return stats.truncnorm.ppf(u, lo, hi, loc=a["mean"], scale=a["std"])

    @property
    def support(self) -> tuple[float, float]:
        """(low, high) of the values it gives (-inf/inf where open)."""
        a = dict(self.args)
        if self.kind == "lognormal":
            return 0.0, math.inf
        return a.get("low", -math.inf), a.get("high", math.inf)

    def log_pdf(self, x):
        """Log density at `x` up to a constant (JAX): inside the support; the caller keeps
        `x` there (a transform onto `support`)."""
        a = dict(self.args)
        if self.kind == "uniform":
            return jnp.zeros_like(x)
        if self.kind == "loguniform":
            return -jnp.log(x)
        if self.kind == "lognormal":
            return -jnp.log(x) - 0.5 * (jnp.log(x / a["median"]) / a["sigma"]) ** 2
        return -0.5 * ((x - a["mean"]) / a["std"]) ** 2

    def describe(self) -> str:
        """As in a TOML file: `dist = "normal", mean = 1, std = 0.1`."""
        return f"dist = {self.kind!r}, " + ", ".join(f"{k} = {v:g}" for k, v in self.args)


__all__ = ["ConfigError", "Distribution"]
