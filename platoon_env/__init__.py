"""platoon-env: a PettingZoo environment of a heterogeneous vehicle platoon (CACC).

The model, the controller, the paper's errata and the assumptions are stated in
`docs/model.md` (the paper by Arevalo-Castiblanco et al., corrected). The environment package
needs only numpy, scipy, gymnasium, pettingzoo and matplotlib.
"""

from platoon_env import platoon_v0
from platoon_env.centralized_env import PlatoonCentralizedEnv, register_envs
from platoon_env.config import EnvConfig
from platoon_env.engine import PlatoonEngine
from platoon_env.env import PlatoonParallelEnv
from platoon_env.graph import TOPOLOGIES, CommunicationGraph
from platoon_env.observations import ObservationLayout
from platoon_env.parameters import KnownParameters, PlantParameters
from platoon_env.scenarios import (
    SCENARIOS,
    RandomizationConfig,
    ScenarioConfig,
    VehicleTable,
    make_scenario,
)
from platoon_env.vector_env import PlatoonVectorEnv

__version__ = "0.1.0"

register_envs()  # gymnasium.make("platoon_env/PlatoonCentralized-v0")

__all__ = [
    "SCENARIOS",
    "TOPOLOGIES",
    "CommunicationGraph",
    "EnvConfig",
    "KnownParameters",
    "ObservationLayout",
    "PlantParameters",
    "PlatoonCentralizedEnv",
    "PlatoonEngine",
    "PlatoonParallelEnv",
    "PlatoonVectorEnv",
    "RandomizationConfig",
    "ScenarioConfig",
    "VehicleTable",
    "make_scenario",
    "platoon_v0",
]
