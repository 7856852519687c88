"""jaxrail: a differentiable JAX simulator of railgun armature dynamics.

The model is docs/model.md (M1-M11): the armature-dynamics model of rail
gouging of the paper it implements, rebuilt where the paper is silent.
Everything is SI, and importing jaxrail turns on JAX's float64
(`jax_enable_x64`) for the whole process; it computes nothing, so
`jaxrail.use_cpu_cores()` right after it gives the ensemble engine every CPU
core.

Layers, each importing only those below it (tests/test_layers.py):
`errors`, `_version`, `_accel` < `physics` < `solve`, `scenario` < `io` < `studies`,
`fitting` < `cli`.
"""

import jax as _jax

_jax.config.update("jax_enable_x64", True)

from jaxrail._version import __version__ as __version__  # noqa: E402
from jaxrail.errors import ConfigError as ConfigError  # noqa: E402
from jaxrail.errors import InputError as InputError  # noqa: E402
from jaxrail.physics.params import Armature as Armature  # noqa: E402
from jaxrail.physics.params import Circuit as Circuit  # noqa: E402
from jaxrail.physics.params import Contact as Contact  # noqa: E402
from jaxrail.physics.params import Friction as Friction  # noqa: E402
from jaxrail.physics.params import Hump as Hump  # noqa: E402
from jaxrail.physics.params import Launcher as Launcher  # noqa: E402
from jaxrail.physics.params import Params as Params  # noqa: E402
from jaxrail.physics.params import Rail as Rail  # noqa: E402
from jaxrail.physics.params import Start as Start  # noqa: E402
from jaxrail.physics.params import Taper as Taper  # noqa: E402
from jaxrail.physics.params import Wear as Wear  # noqa: E402
from jaxrail.physics.state import State as State  # noqa: E402
from jaxrail.scenario.config import Scenario as Scenario  # noqa: E402
from jaxrail.scenario.config import example as example  # noqa: E402
from jaxrail.scenario.config import load_scenario as load_scenario  # noqa: E402
from jaxrail.solve.devices import use_cpu_cores as use_cpu_cores  # noqa: E402
from jaxrail.solve.launch import simulate as simulate  # noqa: E402
from jaxrail.solve.launch import solve_launch as solve_launch  # noqa: E402
from jaxrail.solve.results import ResultCode as ResultCode  # noqa: E402
from jaxrail.solve.results import Solution as Solution  # noqa: E402
from jaxrail.solve.results import Summary as Summary  # noqa: E402
