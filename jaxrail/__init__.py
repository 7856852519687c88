"""jaxrail: a differentiable JAX simulator of railgun armature dynamics.

The model is MODEL.md (M1..M11), reconstructed from Chen et al.'s armature
dynamics paper on rail gouging. Everything is float64 and SI.
"""

import jax as _jax

_jax.config.update("jax_enable_x64", True)

from jaxrail.config import ConfigError as ConfigError  # noqa: E402
from jaxrail.config import Scenario as Scenario  # noqa: E402
from jaxrail.config import load_scenario as load_scenario  # noqa: E402
from jaxrail.examples import example as example  # noqa: E402
from jaxrail.params import Armature as Armature  # noqa: E402
from jaxrail.params import Circuit as Circuit
from jaxrail.params import Contact as Contact
from jaxrail.params import Friction as Friction
from jaxrail.params import Hump as Hump
from jaxrail.params import Launcher as Launcher
from jaxrail.params import Params as Params
from jaxrail.params import Rail as Rail
from jaxrail.params import Start as Start
from jaxrail.params import Taper as Taper
from jaxrail.params import Wear as Wear
from jaxrail.simulate import ResultCode as ResultCode  # noqa: E402
from jaxrail.simulate import Solution as Solution
from jaxrail.simulate import Summary as Summary
from jaxrail.simulate import simulate as simulate
from jaxrail.state import State as State  # noqa: E402

__version__ = "0.1.0"
