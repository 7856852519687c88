"""Scenarios as TOML: a strict schema, validated once, outside jit.

A scenario file has the sections of `SCHEMA` (docs/model.md M2-M9 and the solver),
each key SI unless its name says otherwise: a key given as `<key>_mm`,
`<key>_um`, `<key>_deg`, `<key>_ms` or `<key>_us` is converted at this
boundary. Unknown keys, wrong types, non-finite or non-physical values are
rejected with a `ConfigError` naming the key. Resolution order: defaults
(M9), then a built-in example (M10), then a file, then `--set` overrides.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path
from typing import Any

import diffrax
import numpy as np

from jaxrail._files import read_text_checked
from jaxrail.errors import ConfigError, excerpt
from jaxrail.physics import params as P
from jaxrail.scenario.examples import EXAMPLES

SOLVERS = {"tsit5": diffrax.Tsit5, "dopri5": diffrax.Dopri5, "dopri8": diffrax.Dopri8}


INT32_MAX = 2**31 - 1  # the engine's step counters are int32


def _option(default, unit: str, rule, bounds=None):
    return dataclasses.field(default=default, metadata=dict(unit=unit, rule=rule, key=None, bounds=bounds))


@dataclasses.dataclass(frozen=True)
class SolverOptions:
    """The [solver] section: method (a diffrax solver, `SOLVERS`); rtol, atol:
    the step-size controller's tolerances (atol in SI units of each state);
    t_max: give up at this time [s]; max_steps: step budget of a launch;
    n_save: output times of `simulate`. Declared like the Params fields."""

    method: str = _option("tsit5", "-", tuple(SOLVERS))
    rtol: float = _option(1e-6, "-", "pos", (1e-14, 0.5))
    atol: float = _option(1e-9, "-", "pos", (1e-20, 1.0))
    t_max: float = _option(10e-3, "s", "pos", (1e-9, 10.0))
    max_steps: int = _option(16384, "-", "int_pos", (1, INT32_MAX))
    n_save: int = _option(2001, "-", "int_pos", (2, INT32_MAX))


# Each section of a scenario file and the class whose fields declare its keys
SECTIONS: dict[str, type] = {f.name: f.default_factory for f in dataclasses.fields(P.Params)}
SECTIONS.update(start=P.Start, solver=SolverOptions)


def _declared(cls) -> dict[str, dataclasses.Field]:
    """{TOML key: field} of a section's class (the key is the field's name
    unless its metadata names another)."""
    return {f.metadata.get("key") or f.name: f for f in dataclasses.fields(cls) if "unit" in f.metadata}


# (unit, rule) per key of every section, derived from the fields' declarations
# (`jaxrail.physics.params`): rules pos (> 0), nonneg (>= 0), real (finite),
# frac (0..1), times (>= 0, non-decreasing list), bool, int_pos, or a tuple of
# allowed strings. Circuit keys other than t_trigger take a scalar or a list of K.
SCHEMA: dict[str, dict[str, tuple[str, Any]]] = {
    section: {key: (f.metadata["unit"], f.metadata["rule"]) for key, f in _declared(cls).items()}
    for section, cls in SECTIONS.items()
}
_FIELDS = {(section, key): f.name for section, cls in SECTIONS.items() for key, f in _declared(cls).items()}
# The accepted range (lo, hi) of each key [SI, inclusive], from the same
# declarations (None: the rule alone, for switches and strings)
BOUNDS: dict[str, dict[str, tuple[float, float] | None]] = {
    section: {key: f.metadata.get("bounds") for key, f in _declared(cls).items()} for section, cls in SECTIONS.items()
}


def field_name(section: str, key: str) -> str:
    """The attribute that holds `section.key` (`friction.lambda` is `lam`)."""
    return _FIELDS[section, key]


# suffix -> (unit it converts to, factor)
SUFFIXES = {
    "_mm": ("m", 1e-3),
    "_um": ("m", 1e-6),
    "_deg": ("rad", math.pi / 180),
    "_ms": ("s", 1e-3),
    "_us": ("s", 1e-6),
}


def defaults() -> dict[str, dict[str, Any]]:
    """The M9 defaults as a plain nested dict of SI values."""
    instances = {f.name: getattr(P.Params(), f.name) for f in dataclasses.fields(P.Params)}
    instances.update(start=P.Start(), solver=SolverOptions())
    out: dict[str, dict[str, Any]] = {}
    for section, keys in SCHEMA.items():
        out[section] = {}
        for key in keys:
            value = getattr(instances[section], field_name(section, key))
            if hasattr(value, "shape"):
                value = np.asarray(value).tolist()
                # module arrays with one value (M9) stay scalars, broadcast to K
                if isinstance(value, list) and key != "t_trigger" and len(set(value)) == 1:
                    value = value[0]
            out[section][key] = value
    return out


def _split_suffix(section: str, key: str) -> tuple[str, float]:
    if key in SCHEMA[section]:
        return key, 1.0
    for suffix, (unit, factor) in SUFFIXES.items():
        base = key[: -len(suffix)]
        if key.endswith(suffix) and base in SCHEMA[section] and SCHEMA[section][base][0] == unit:
            return base, factor
    raise ConfigError(f"unknown key {excerpt(f'{section}.{key}')} (known: {', '.join(SCHEMA[section])})")


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _check(section: str, key: str, value, factor: float, given: str | None = None):
    """Validate one value and convert it to SI; raise ConfigError naming the
    key (and `given`, the key as written, where a unit suffix converted it)."""
    name = f"{section}.{key}"
    unit, rule = SCHEMA[section][key]
    bounds = BOUNDS[section][key]
    if rule == "bool":
        if not isinstance(value, bool):
            raise ConfigError(f"{name} must be true or false, got {excerpt(value)}")
        return value
    if isinstance(rule, tuple):
        if not isinstance(value, str) or value not in rule:
            raise ConfigError(f"{name} must be one of {', '.join(rule)}, got {excerpt(value)}")
        return value
    if rule == "int_pos":
        lo, hi = bounds
        if isinstance(value, float) and value.is_integer():  # 1e4 or a swept 100.0: an integer written as a float
            if not lo <= value <= hi:
                raise ConfigError(f"{name} must be an integer in [{lo}, {hi}], got {value:g}")
            value = int(value)
        if not (isinstance(value, int) and not isinstance(value, bool)) or value <= 0:
            raise ConfigError(f"{name} must be a positive integer, got {excerpt(value)}")
        if not lo <= value <= hi:
            raise ConfigError(f"{name} must be an integer in [{lo}, {hi}], got {excerpt(value)}")
        return value
    is_list = isinstance(value, list)
    if is_list and not (section == "circuit"):
        raise ConfigError(f"{name} must be a number, got a list")
    if rule == "times" and not is_list:
        value, is_list = [value], True
    items = value if is_list else [value]
    if is_list and not items:
        raise ConfigError(f"{name} must not be empty")
    if is_list and len(items) > P.MAX_MODULES:
        raise ConfigError(f"{name} has {len(items)} values; a circuit has at most {P.MAX_MODULES} modules")
    for v in items:
        if not _is_number(v):
            raise ConfigError(f"{name} must be a number [{unit}], got {excerpt(v)}")
        try:
            finite = math.isfinite(v)
        except OverflowError:  # an integer beyond float64 (TOML allows any)
            raise ConfigError(f"{name} = {excerpt(v)} is beyond any float64 [{unit}]") from None
        if not finite:
            raise ConfigError(f"{name} must be finite, got {v!r}")
    items = [float(v) * factor for v in items]
    checks = {
        "pos": (lambda v: v > 0, "must be > 0"),
        "nonneg": (lambda v: v >= 0, "must be >= 0"),
        "frac": (lambda v: 0 <= v <= 1, "must lie in [0, 1]"),
        "times": (lambda v: v >= 0, "must be >= 0"),
        "real": (lambda v: True, ""),
    }
    ok, message = checks[rule]
    for v in items:
        if not ok(v):
            raise ConfigError(f"{name} {message} [{unit}], got {v:g}")
    if rule == "times" and any(b < a for a, b in zip(items, items[1:])):
        raise ConfigError(f"{name} must be in non-decreasing order, got {excerpt(items)}")
    if bounds is not None:
        lo, hi = bounds
        for v in items:
            if not lo <= v <= hi:
                where = "the range the model accepts (docs/model.md, Accepted ranges)"
                if given and given != key:  # say it in the unit the key was given in
                    raise ConfigError(
                        f"{section}.{given} must lie in [{lo / factor:g}, {hi / factor:g}] ({name} in "
                        f"[{lo:g}, {hi:g}] {unit}, {where}), got {v / factor:g}"
                    )
                in_unit = "" if unit == "-" else f" {unit}"
                raise ConfigError(f"{name} must lie in [{lo:g}, {hi:g}]{in_unit}, {where}, got {v:g}")
    return items if is_list else items[0]


def merge(base: dict, update: dict, source: str) -> dict:
    """Validate `update` (sections of keys) and merge it into a copy of `base`."""
    out = {s: dict(v) for s, v in base.items()}
    if not isinstance(update, dict):
        raise ConfigError(f"{source}: expected a table of sections")
    for section, table in update.items():
        if section not in SCHEMA:
            raise ConfigError(f"{source}: unknown section [{excerpt(section)[1:-1]}] (known: {', '.join(SCHEMA)})")
        if not isinstance(table, dict):
            raise ConfigError(f"{source}: [{section}] must be a table of keys")
        seen: dict[str, str] = {}
        for key, value in table.items():
            base_key, factor = _split_suffix(section, key)
            if base_key in seen:
                raise ConfigError(f"{source}: {section}.{base_key} given twice (as {seen[base_key]} and {key})")
            seen[base_key] = key
            out[section][base_key] = _check(section, base_key, value, factor, key)
    return out


SPEED_OF_LIGHT = 299_792_458.0  # [m/s]

# The keys that `cross_check` reads: a --vary draw of any of them is checked
# launch by launch (jaxrail.studies.sampling.validate_inputs)
CROSS_KEYS = frozenset(
    {
        "friction.mu_s", "friction.mu_d", "armature.eps", "armature.a", "armature.m", "launcher.d0",
        "taper.Delta_d", "contact.Delta_f", "contact.Delta_r", "contact.k_f", "contact.k_r", "hump.A_h",
        "circuit.C", "circuit.U0", "start.x0", "start.theta0", "start.v_x0", "start.omega0",
    }
)  # fmt: skip


def cross_check(get, n: int) -> tuple[int, str] | None:
    """The bounds that tie keys together (docs/model.md, Accepted ranges),
    for n launches at once: `get(section, key)` gives a key's SI values as a
    float array of shape (n,), circuit keys (n, K) or (n, 1) (a key the same
    for every launch may give one row instead of n: NumPy broadcasts it, so
    nothing of size n x K is made unless a circuit key varies). Returns (the
    first launch that breaks a rule, the message naming the keys and the
    bound), or None. `_check_consistency` runs it on one scenario and
    `jaxrail.studies.sampling.validate_inputs` on the drawn inputs, so the
    rules are stated once."""
    del n  # the rows are the arrays' own

    def rows(a) -> np.ndarray:
        a = np.asarray(a)
        return a.reshape(a.shape[0], -1) if a.ndim else a.reshape(1, 1)

    def first(bad) -> int | None:
        bad = rows(bad).any(axis=1)
        return int(np.argmax(bad)) if bad.any() else None

    def at(a, j):
        r = rows(a)
        return float(r[min(j, r.shape[0] - 1)].max())

    mu_s, mu_d = get("friction", "mu_s"), get("friction", "mu_d")
    if (j := first(mu_d > mu_s)) is not None:
        return j, f"friction.mu_d must not exceed friction.mu_s ({at(mu_d, j):g} > {at(mu_s, j):g})"
    a, eps = get("armature", "a"), get("armature", "eps")
    if (j := first(eps >= a)) is not None:
        return j, (
            f"armature.eps ({at(eps, j):g} m) must be smaller than armature.a ({at(a, j):g} m) "
            "(front contact ahead of the mass centre, M4)"
        )
    if (j := first(eps <= -a)) is not None:
        return j, (
            f"armature.eps ({at(eps, j):g} m) must be larger than -armature.a ({-at(a, j):g} m) "
            "(rear contact behind the mass centre, M4)"
        )
    d0 = get("launcher", "d0")
    for section, key, what in (
        ("taper", "Delta_d", "a rail moved inward by d0 or more closes the bore"),
        ("contact", "Delta_f", "an interference of d0 or more puts the contact through the rail"),
        ("contact", "Delta_r", "an interference of d0 or more puts the contact through the rail"),
        ("hump", "A_h", "a hump of d0 or more closes the bore"),
    ):
        v = get(section, key)
        if (j := first(np.abs(v) >= d0)) is not None:
            return j, (
                f"{section}.{key} ({at(v, j):g} m) must be smaller than launcher.d0 ({at(d0, j):g} m) "
                f"in magnitude: {what}"
            )
    # the start inside the bore: the mass centre and the front and rear contact
    # points (x - eta sin theta, M4) within the rails' half spacing d0
    x0, theta0 = get("start", "x0"), get("start", "theta0")
    eta_f, eta_r = a - eps, -(a + eps)
    widest = np.maximum(
        np.abs(x0), np.maximum(np.abs(x0 - eta_f * np.sin(theta0)), np.abs(x0 - eta_r * np.sin(theta0)))
    )
    if (j := first(widest >= d0)) is not None:
        return j, (
            f"start.x0 = {at(x0, j):g} m with start.theta0 = {at(theta0, j):g} rad puts the armature's contacts "
            f"at |x| = {at(widest, j):g} m, outside the bore: they must stay within launcher.d0 = {at(d0, j):g} m "
            "of the axis (the rails' half spacing)"
        )
    # the start's lateral speed at the contacts: with more, the armature's
    # kinetic energy would carry a contact spring past the rail face
    # (m v^2 / 2 = k delta^2 / 2 with delta = d0, on the softer spring)
    v_x0, omega0 = get("start", "v_x0"), get("start", "omega0")
    m = get("armature", "m")
    k_min = np.minimum(get("contact", "k_f"), get("contact", "k_r"))
    v_contact = np.abs(v_x0) + np.maximum(np.abs(eta_f), np.abs(eta_r)) * np.abs(omega0)
    v_limit = d0 * np.sqrt(k_min / m)
    if (j := first(v_contact >= v_limit)) is not None:
        return j, (
            f"start.v_x0 = {at(v_x0, j):g} m/s and start.omega0 = {at(omega0, j):g} rad/s move the contacts "
            f"sideways at {at(v_contact, j):g} m/s; from d0 sqrt(min(k_f, k_r) / m) = {at(v_limit, j):g} m/s on, "
            "the armature's kinetic energy drives a contact past the rail face"
        )
    # the speed the stored energy sum C U0^2 / 2 could give the armature
    energy = 0.5 * np.sum(get("circuit", "C") * get("circuit", "U0") ** 2, axis=-1)
    v_max = np.sqrt(2.0 * energy / m)
    if (j := first(v_max >= SPEED_OF_LIGHT)) is not None:
        return j, (
            f"the stored energy sum C U0^2 / 2 = {at(energy, j):g} J would give the armature up to "
            f"sqrt(2 E / m) = {at(v_max, j):g} m/s, beyond the speed of light: the model is Newtonian "
            "(lower circuit.U0 or circuit.C, or raise armature.m)"
        )
    return None


def _check_consistency(cfg: dict) -> None:
    """Cross-key checks: module arrays of one length K, then `cross_check`."""
    circuit = cfg["circuit"]
    k = len(circuit["t_trigger"])
    for key in ("C", "U0", "L_k", "R_k"):
        v = circuit[key]
        if isinstance(v, list) and len(v) != k:
            raise ConfigError(f"circuit.{key} has {len(v)} values but circuit.t_trigger defines {k} modules")

    def get(section, key):
        v = np.asarray(cfg[section][key], dtype=float)
        return np.broadcast_to(v, (1, k)) if section == "circuit" else v.reshape(1)

    broken = cross_check(get, 1)
    if broken is not None:
        raise ConfigError(broken[1])


def parse_override(text: str) -> dict:
    """`section.key=value` (value in TOML syntax, bare words as strings) -> dict."""
    if "=" not in text or "." not in text.split("=", 1)[0]:
        raise ConfigError(f"--set expects section.key=value, got {excerpt(text)}")
    path, raw = text.split("=", 1)
    section, key = path.strip().split(".", 1)
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return {section: {key: value}}


MAX_TOML_BYTES = 1 << 20  # a scenario file is a few kB; 1 MiB is refused (`read_text_checked`)


def read_toml(path: str | Path) -> dict:
    """The tables of a scenario TOML file (`-`: standard input), read with
    `jaxrail._files.read_text_checked` (regular files of at most
    MAX_TOML_BYTES, UTF-8, a byte-order mark dropped)."""
    text = read_text_checked(path, "scenario file", MAX_TOML_BYTES, ConfigError)
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML ({excerpt(str(e), 200)[1:-1]})") from None


@dataclasses.dataclass(frozen=True)
class Scenario:
    """A validated scenario: the resolved SI config and what it builds."""

    config: dict
    name: str = "custom"

    @property
    def params(self) -> P.Params:
        c = self.config
        k = len(c["circuit"]["t_trigger"])
        circuit = P.Circuit(**{key: np.broadcast_to(np.asarray(v, float), (k,)) for key, v in c["circuit"].items()})

        def build(cls, section, **static):
            kw = {field_name(section, key): v for key, v in c[section].items() if key not in static}
            return cls(**kw, **static)

        return P.Params(
            circuit=circuit,
            launcher=build(P.Launcher, "launcher"),
            armature=build(P.Armature, "armature"),
            contact=build(P.Contact, "contact"),
            friction=build(P.Friction, "friction"),
            wear=build(P.Wear, "wear", enabled=c["wear"]["enabled"]),
            rail=build(P.Rail, "rail"),
            taper=build(P.Taper, "taper"),
            hump=build(P.Hump, "hump", rails=c["hump"]["rails"]),
        )

    @property
    def start(self) -> P.Start:
        return P.Start(**self.config["start"])

    @property
    def solver_options(self) -> dict:
        """Keyword arguments for `simulate` from the [solver] section."""
        s = dict(self.config["solver"])
        s["solver"] = SOLVERS[s.pop("method")]()
        return s

    def with_overrides(self, overrides: dict, source: str = "override") -> Scenario:
        cfg = merge(self.config, overrides, source)
        _check_consistency(cfg)
        return Scenario(cfg, self.name)


def load_scenario(example: int | None = None, config: str | Path | None = None, overrides=()) -> Scenario:
    """Resolve a scenario: M9 defaults < example No. `example` (M10) < file < overrides.

    overrides: `section.key=value` strings (as the CLI's --set) or dicts.
    Raises ConfigError with a one-line message naming what is wrong.
    """
    cfg, name = defaults(), "defaults"
    if example is not None:
        if example not in EXAMPLES:
            raise ConfigError(f"unknown example {example!r}: choose 1..{len(EXAMPLES)}")
        cfg, name = merge(cfg, EXAMPLES[example], f"example {example:02d}"), f"No.{example:02d}"
    if config is not None:
        cfg, name = merge(cfg, read_toml(config), str(config)), "stdin" if str(config) == "-" else Path(config).stem
    for o in overrides:
        cfg = merge(cfg, parse_override(o) if isinstance(o, str) else o, "--set")
    _check_consistency(cfg)
    return Scenario(cfg, name)


def to_toml(cfg: dict) -> str:
    """The resolved config as TOML, each key's unit as a comment."""
    lines = []
    for section, table in cfg.items():
        lines.append(f"[{section}]")
        for key, value in table.items():
            unit = SCHEMA[section][key][0]
            lines.append(f"{key} = {_toml_value(value)}  # [{unit}]")
        lines.append("")
    return "\n".join(lines)


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(v)


def units() -> dict:
    """{section: {key: unit}} for every key of the schema."""
    return {s: {k: u for k, (u, _) in keys.items()} for s, keys in SCHEMA.items()}


def bounds() -> dict:
    """{section: {key: [lo, hi]}} [SI] for every numeric key (docs/model.md,
    Accepted ranges; the fractions [0, 1] by their rule)."""
    out: dict[str, dict] = {}
    for section, keys in SCHEMA.items():
        for key, (_, rule) in keys.items():
            b = BOUNDS[section][key] or ((0.0, 1.0) if rule == "frac" else None)
            if b is not None:
                out.setdefault(section, {})[key] = list(b)
    return out


def example(no: int) -> Scenario:
    """The Scenario of the paper's example No. `no` (1..11, docs/model.md M10)."""
    return load_scenario(example=no)
