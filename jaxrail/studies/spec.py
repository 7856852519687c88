"""What decides every per-launch number of an ensemble: `EnsembleSpec`, its
fingerprint and hash (the checkpoint's and results file's identity).

The fingerprint holds the resolved configuration, the distributions, the
seed, the solver settings, the gouging thresholds (docs/model.md M11) and a
digest of the source of the modules that compute a launch, so that a resume
never mixes numbers made by other code or settings.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
from pathlib import Path

import numpy as np

from jaxrail.physics.gouging import Thresholds
from jaxrail.scenario.config import Scenario
from jaxrail.solve.engine import DEFAULT_LANES
from jaxrail.studies.sampling import START_KEYS, Distribution, check_seed, sample_inputs

FORMAT_VERSION = 2  # 2: NaN where a launch did not reach the muzzle, CF flags and units throughout, chunk records


# The source whose code decides the per-launch numbers (hashed into the
# configuration hash, so a checkpoint is not resumed by changed code): the
# model, the solvers, the compiled kernels and the sampling of the inputs.
_PACKAGE = Path(__file__).resolve().parent.parent
NUMERICS_SOURCES = ("physics", "solve", "_accel", "studies/sampling.py")


@functools.lru_cache(maxsize=1)
def code_digest() -> str:
    """sha256 of the source files of `NUMERICS_SOURCES`, in sorted order."""
    h = hashlib.sha256()
    for name in NUMERICS_SOURCES:
        path = _PACKAGE / name
        for f in sorted(path.rglob("*.py")) if path.is_dir() else [path]:
            h.update(f.relative_to(_PACKAGE).as_posix().encode())
            h.update(f.read_bytes())
    return h.hexdigest()


@dataclasses.dataclass(frozen=True)
class EnsembleSpec:
    """What determines every per-launch number of an ensemble (n aside).

    scenario: the resolved scenario (its [solver] section gives rtol, atol,
    t_max, max_steps, method); seed: root of the launch keys;
    distributions: the varied inputs (`sampling.resolve_distributions`);
    lanes: the engine's lane count (None: its default; speed only, so not
    hashed); thresholds: gouging
    criterion thresholds (`jaxrail.physics.gouging.Thresholds` keywords, SI), empty
    for the defaults."""

    scenario: Scenario
    seed: int
    distributions: tuple[Distribution, ...]
    lanes: int | None = None
    thresholds: tuple[tuple[str, float], ...] = ()

    def __post_init__(self):
        check_seed(self.seed)
        if self.lanes is None:
            object.__setattr__(self, "lanes", DEFAULT_LANES)
        if not (isinstance(self.lanes, (int, np.integer)) and self.lanes >= 1):
            raise ValueError(f"lanes must be a positive integer, got {self.lanes!r}")
        object.__setattr__(self, "lanes", int(self.lanes))
        object.__setattr__(self, "thresholds", tuple(sorted((k, float(v)) for k, v in dict(self.thresholds).items())))

    @property
    def solver(self) -> dict:
        """The scenario's [solver] section without the output-only n_save."""
        return {k: v for k, v in self.scenario.config["solver"].items() if k != "n_save"}

    def fingerprint(self) -> dict:
        """Plain data hashed by `config_hash` (the number of launches aside:
        launch j does not depend on how many follow it)."""
        from jaxrail._version import __version__

        cfg = {s: t for s, t in self.scenario.config.items() if s != "solver"}
        return {
            "format": FORMAT_VERSION,
            "jaxrail_version": __version__,
            "config": cfg,
            "solver": self.solver,
            "distributions": [d.to_dict() for d in self.distributions],
            "seed": self.seed,
            "code": code_digest(),
            "thresholds": self.resolved_thresholds(),
        }

    def resolved_thresholds(self) -> dict:
        """Every gouging threshold in force (the given ones over the
        defaults of `jaxrail.physics.gouging.Thresholds`; v_g None means each
        launch's v_cr)."""
        t = Thresholds(**dict(self.thresholds))
        out = {}
        for f in dataclasses.fields(t):
            value = getattr(t, f.name)
            out[f.name] = None if value is None else float(np.asarray(value))
        return out

    def config_hash(self) -> str:
        text = json.dumps(self.fingerprint(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()

    def inputs(self, indices) -> dict[str, np.ndarray]:
        """SI inputs of the launches `indices`: every start key (drawn or the
        scenario's) and every varied parameter, {section.key: (len,)}."""
        indices = np.asarray(indices)
        drawn = sample_inputs(self.distributions, self.seed, indices)
        start = self.scenario.config["start"]
        out = {f"start.{k}": np.full(indices.shape, float(start[k])) for k in START_KEYS}
        out.update(drawn)
        return out


def make_spec(scenario, seed, vary=(), *, default_starts=True, lanes=None, thresholds=None) -> EnsembleSpec:
    """The EnsembleSpec `run_ensemble` runs for these arguments."""
    from jaxrail.studies.sampling import resolve_distributions

    distributions = resolve_distributions(vary, default_starts)
    return EnsembleSpec(scenario, int(seed), distributions, lanes, tuple((thresholds or {}).items()))
