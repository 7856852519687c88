"""Declared input distributions of a Monte Carlo ensemble, and seeded sampling.

A distribution is declared against a scenario key, `section.key` as in
`jaxrail.scenario.config` (units as the key says: `start.theta0_deg=normal(0, 0.1)` is
in degrees, `hump.A_h_mm=uniform(0, 1)` in mm; the values are converted to SI
here, at the input boundary). Kinds:

- `normal(mean, std)`
- `uniform(low, high)`
- `lognormal(median, sigma)`: ln X ~ N(ln median, sigma^2); median in the
  key's unit, sigma dimensionless (numpy's `mean` is ln median)
- `fixed(value)`, or a bare number

Determinism: the inputs of launch j are a function of (seed, j) alone. The
key of launch j is `fold_in(key(seed), j)`, and each varied quantity draws from
`fold_in(launch key, crc32(name))`, so adding a `--vary` does not change the
draws of the others. Only integer random bits come from JAX (threefry, exact
whatever the batch shape); the conversion to floats is elementwise NumPy/SciPy,
so the same launch gets the same bits whatever the chunk, device or resume.
"""

from __future__ import annotations

import dataclasses
import math
import re

import jax
import jax.numpy as jnp
import numpy as np
import scipy.special

from jaxrail.errors import ConfigError, excerpt
from jaxrail.physics.roughness import _bits, _stream_id  # the per-launch counter streams, one definition
from jaxrail.scenario.config import CROSS_KEYS, SCHEMA, Scenario, _split_suffix, cross_check, merge

KINDS = {"normal": ("mean", "std"), "uniform": ("low", "high"), "lognormal": ("median", "sigma"), "fixed": ("value",)}

START_KEYS = ("x0", "theta0", "v_x0", "omega0")

# An ensemble replaces the example's fixed start by these (the paper's magnitudes, docs/model.md M10).
DEFAULT_START_SPECS = ("start.x0_mm=normal(0, 0.1)", "start.theta0_deg=normal(0, 0.1)")

# Keys that cannot be drawn per launch: static switches change the traced
# program, the trigger list fixes the step controller's jump times.
_NOT_VARIABLE = {
    ("wear", "enabled"): "a static switch",
    ("hump", "rails"): "a static switch",
    ("circuit", "t_trigger"): "the list of trigger times (jump times of the step controller)",
}

_SPEC = re.compile(r"^\s*([A-Za-z_][A-Za-z0-9_]*)\s*\((.*)\)\s*$")


@dataclasses.dataclass(frozen=True)
class Distribution:
    """One varied quantity: `section`.`key` (SI base key), a kind and its SI
    arguments (`args`, in the order of `KINDS[kind]`); `spec` is the text it
    was declared with."""

    section: str
    key: str
    kind: str
    args: tuple[float, ...]
    spec: str

    @property
    def name(self) -> str:
        """`section.key`, the SI key."""
        return f"{self.section}.{self.key}"

    @property
    def unit(self) -> str:
        return SCHEMA[self.section][self.key][0]

    def to_dict(self) -> dict:
        return {"name": self.name, "kind": self.kind, "args_si": list(self.args), "unit": self.unit, "spec": self.spec}

    def transform(self, u: np.ndarray) -> np.ndarray:
        """Map uniform variates u in (0, 1) to this distribution (elementwise)."""
        with np.errstate(over="ignore", invalid="ignore"):  # an overflowing draw is inf, refused by validate_inputs
            if self.kind == "fixed":
                return np.full(u.shape, self.args[0])
            if self.kind == "uniform":
                low, high = self.args
                return low + (high - low) * u
            z = scipy.special.ndtri(u)
            if self.kind == "normal":
                mean, std = self.args
                return mean + std * z
            median, sigma = self.args
            return median * np.exp(sigma * z)


def parse_distribution(text: str) -> Distribution:
    """`section.key=kind(args)` (or `section.key=number`) -> Distribution.

    Raises ConfigError naming the key or the argument that is wrong."""
    if "=" not in text:
        raise ConfigError(f"--vary expects section.key=dist(...), got {excerpt(text)}")
    path, rhs = (s.strip() for s in text.split("=", 1))
    if path.count(".") != 1:
        raise ConfigError(f"--vary expects section.key=dist(...), got {excerpt(text)}")
    section, raw_key = path.split(".")
    if section not in SCHEMA or section == "solver":
        known = ", ".join(s for s in SCHEMA if s != "solver")
        raise ConfigError(f"--vary {path}: unknown section '{section}' (known: {known})")
    key, factor = _split_suffix(section, raw_key)
    if (section, key) in _NOT_VARIABLE:
        raise ConfigError(f"--vary {path}: cannot be varied per launch ({_NOT_VARIABLE[section, key]})")
    rule = SCHEMA[section][key][1]
    if isinstance(rule, tuple) or rule in ("bool", "int_pos", "int_nonneg"):
        raise ConfigError(f"--vary {path}: not a real-valued key")

    m = _SPEC.match(rhs)
    if m is None:
        kind, arg_texts = "fixed", [rhs]
    else:
        kind, inner = m.group(1).lower(), m.group(2)
        arg_texts = [a.strip() for a in inner.split(",")] if inner.strip() else []
    if kind not in KINDS:
        raise ConfigError(f"--vary {path}: unknown distribution '{kind}' (known: {', '.join(KINDS)})")
    names = KINDS[kind]
    if len(arg_texts) != len(names):
        raise ConfigError(
            f"--vary {path}: {kind} takes {len(names)} argument(s) ({', '.join(names)}), got {excerpt(rhs)}"
        )
    values = []
    for name, a in zip(names, arg_texts):
        try:
            v = float(a)
        except ValueError:
            raise ConfigError(f"--vary {path}: {kind} {name} must be a number, got {excerpt(a)}") from None
        if not math.isfinite(v):
            raise ConfigError(f"--vary {path}: {kind} {name} must be finite, got {excerpt(a)}")
        values.append(v)
    if kind == "normal" and values[1] < 0:
        raise ConfigError(f"--vary {path}: normal std must be >= 0, got {values[1]:g}")
    if kind == "uniform" and values[1] < values[0]:
        raise ConfigError(f"--vary {path}: uniform high must be >= low, got ({values[0]:g}, {values[1]:g})")
    if kind == "lognormal":
        if values[0] <= 0:
            raise ConfigError(f"--vary {path}: lognormal median must be > 0, got {values[0]:g}")
        if values[1] < 0:
            raise ConfigError(f"--vary {path}: lognormal sigma must be >= 0, got {values[1]:g}")
        args = (values[0] * factor, values[1])
    else:
        args = tuple(v * factor for v in values)
    return Distribution(section, key, kind, tuple(float(a) for a in args), text.strip())


def resolve_distributions(vary=(), default_starts: bool = True) -> tuple[Distribution, ...]:
    """The distributions of an ensemble: the default random starts
    (`DEFAULT_START_SPECS`, unless `default_starts` is False) replaced or
    extended by `vary` (strings `section.key=dist(...)` or Distributions).
    A key given twice in `vary` is an error. Sorted by name."""
    declared: dict[str, Distribution] = {}
    for v in vary:
        d = v if isinstance(v, Distribution) else parse_distribution(v)
        if d.name in declared:
            raise ConfigError(f"--vary {d.name} given twice ({excerpt(declared[d.name].spec)} and {excerpt(d.spec)})")
        declared[d.name] = d
    out = {d.name: d for d in map(parse_distribution, DEFAULT_START_SPECS)} if default_starts else {}
    out.update(declared)
    return tuple(out[name] for name in sorted(out))


def uniform_variates(seed: int, indices, names) -> np.ndarray:
    """Uniform variates in (0, 1), shape (len(indices), len(names)): entry
    (a, b) depends only on (seed, indices[a], names[b]). Exact: 53 random
    bits of a threefry draw, centred in their interval (never 0 or 1)."""
    indices = np.asarray(indices, dtype=np.uint32)
    if not names or indices.size == 0:
        return np.zeros((indices.size, len(names)))
    check_seed(seed)
    streams = jnp.asarray([_stream_id(n) for n in names], dtype=jnp.uint32)
    bits = np.asarray(_bits(jax.random.key(seed), jnp.asarray(indices), streams))
    return ((bits >> np.uint64(11)).astype(np.float64) + 0.5) * 2.0**-53


def check_seed(seed) -> int:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < 2**32:
        raise ConfigError(f"seed must be an integer in [0, 2^32), got {seed!r}")
    return int(seed)


def sample_inputs(distributions, seed: int, indices) -> dict[str, np.ndarray]:
    """The SI values of every distribution for the launches `indices`:
    {name: float64 array (len(indices),)}. Launch j's values depend only on
    (seed, j)."""
    distributions = tuple(distributions)
    names = [d.name for d in distributions]
    u = uniform_variates(seed, indices, names)
    return {d.name: d.transform(u[:, b]) for b, d in enumerate(distributions)}


def validate_inputs(scenario: Scenario, inputs: dict[str, np.ndarray], indices=None, what: str = "--vary") -> None:
    """Check the drawn values with the scenario schema's own rules (sign,
    accepted range, the cross-key bounds of `config.cross_check`); raise
    ConfigError naming the key and the first launch whose draw is not
    physical. The single-key rules are intervals, so a key's smallest and
    largest draws decide them; the cross-key bounds are evaluated for every
    launch at once (NumPy), when a key they read is varied."""
    if not inputs:
        return
    n = len(next(iter(inputs.values())))
    indices = np.arange(n) if indices is None else np.asarray(indices)
    base = scenario.config

    def drawn(a: int, names) -> str:
        return ", ".join(f"{name}={float(inputs[name][a]):g}" for name in names)

    for name, values in inputs.items():
        bad = ~np.isfinite(values)
        if bad.any():
            raise ConfigError(f"{what} {name}: launch {indices[int(np.argmax(bad))]} drew a non-finite value")
        section, key = name.split(".")
        for a in (int(np.argmin(values)), int(np.argmax(values))):
            try:
                merge(base, {section: {key: float(values[a])}}, f"launch {indices[a]}")
            except ConfigError as e:
                raise ConfigError(f"{what}: launch {indices[a]} drew {drawn(a, [name])}, not physical: {e}") from None
    if not CROSS_KEYS & set(inputs):
        return
    k = len(base["circuit"]["t_trigger"])

    def get(section, key):  # a varied key: one row per launch; the others one row (broadcast)
        name = f"{section}.{key}"
        if name in inputs:
            v = np.asarray(inputs[name], dtype=float)
            return v[:, None] if section == "circuit" else v
        v = np.asarray(base[section][key], dtype=float)
        return np.broadcast_to(v, (1, k)) if section == "circuit" else v.reshape(1)

    broken = cross_check(get, n)
    if broken is not None:
        a, message = broken
        names = sorted(CROSS_KEYS & set(inputs))
        raise ConfigError(f"{what}: launch {indices[a]} drew {drawn(a, names)}, not physical: {message}")


# The per-launch draws of the rail roughness (docs/model.md M8): leaves of
# `Params.roughness` without a TOML key, and the dimensions they have beside
# `launch` in the results file.
ROUGHNESS_DRAWS = {"roughness.jitter": ("roughness_mode",), "roughness.coef": ("roughness_coef", "roughness_mode")}


def roughness_inputs(scenario: Scenario, seed: int, indices) -> dict[str, np.ndarray]:
    """The roughness draws of the launches `indices` ({} without roughness):
    `roughness.jitter` (len, N) and `roughness.coef` (len, 4, N), launch j's
    from (seed, j) as every other input, or with `roughness.per_launch`
    false every launch's from (roughness.seed, roughness.launch)
    (`jaxrail.physics.roughness.draw_modes`)."""
    from jaxrail.physics.roughness import draw_modes

    rough = scenario.config["roughness"]
    if rough["rails"] == "none":
        return {}
    indices = np.asarray(indices)
    if rough["per_launch"]:
        jitter, coef = draw_modes(seed, indices, rough["modes"])
    else:
        jitter, coef = draw_modes(rough["seed"], [rough["launch"]], rough["modes"])
        jitter = np.repeat(jitter, indices.size, axis=0)
        coef = np.repeat(coef, indices.size, axis=0)
    return {"roughness.jitter": jitter, "roughness.coef": coef}


def apply_inputs(params, start, inputs: dict[str, np.ndarray]):
    """Batched (Params, Start) for the launches whose SI `inputs` are given
    ({name: array (b,)}): every leaf broadcast to (b, ...), the varied ones set.
    A varied circuit key (shape (K,)) takes the drawn value for every module."""
    import equinox as eqx

    from jaxrail.scenario.config import field_name
    from jaxrail.solve.engine import broadcast_batch

    b = len(next(iter(inputs.values()))) if inputs else 1
    params, start = broadcast_batch(params, b), broadcast_batch(start, b)
    for name, values in inputs.items():
        section, key = name.split(".")
        v = jnp.asarray(values, dtype=jnp.float64)
        if name in ROUGHNESS_DRAWS:  # a leaf per launch of its own shape
            params = eqx.tree_at(lambda p, k=key: getattr(p.roughness, k), params, v)
            continue
        field = field_name(section, key)
        if section == "start":
            start = eqx.tree_at(lambda s, f=field: getattr(s, f), start, v)
        else:
            leaf = getattr(getattr(params, section), field)
            v = jnp.broadcast_to(v.reshape((b,) + (1,) * (leaf.ndim - 1)), leaf.shape)
            params = eqx.tree_at(lambda p, s=section, f=field: getattr(getattr(p, s), f), params, v)
    return params, start
