"""cvsjax: a differentiable JAX model of the cardiovascular system with mitral valve dynamics.

Smith et al. 2004 closed loop with the Paeme et al. 2011 mitral aperture; see MODEL.md.
"""

import jax

jax.config.update("jax_enable_x64", True)  # before any array exists

from .metrics import METRIC_NAMES as METRIC_NAMES  # noqa: E402
from .metrics import METRIC_UNITS as METRIC_UNITS  # noqa: E402
from .metrics import metrics as metrics  # noqa: E402
from .model import SIGNAL_NAMES as SIGNAL_NAMES  # noqa: E402
from .model import SIGNAL_UNITS as SIGNAL_UNITS  # noqa: E402
from .model import STATE_NAMES as STATE_NAMES  # noqa: E402
from .parameters import NAMES as NAMES  # noqa: E402
from .parameters import PRESETS as PRESETS  # noqa: E402
from .parameters import UNITS as UNITS  # noqa: E402
from .parameters import Parameters as Parameters  # noqa: E402
from .parameters import initial_state as initial_state  # noqa: E402
from .parameters import load_json as load_json  # noqa: E402
from .parameters import preset as preset  # noqa: E402
from .parameters import save_json as save_json  # noqa: E402
from .parameters import with_values as with_values  # noqa: E402
from .results import RESULTS as RESULTS  # noqa: E402
from .simulate import Solution as Solution  # noqa: E402
from .simulate import simulate as simulate  # noqa: E402
from .smoothing import Smoothing as Smoothing  # noqa: E402
from .solver import Kvaerno5 as Kvaerno5  # noqa: E402
from .solver import Rodas4 as Rodas4  # noqa: E402
from .steady import SteadyState as SteadyState  # noqa: E402
from .steady import steady_beat as steady_beat  # noqa: E402
from .steady import steady_state as steady_state  # noqa: E402

__version__ = "0.1.0"
