"""The two applications as Gymnasium environments (the ``gym`` extra; ``docs/gym.md``).

Importing this package registers them::

    import gymnasium, instructmpc.gym
    env = gymnasium.make("instructmpc/RobotWind-v0")        # RobotWindEnv
    env = gymnasium.make("instructmpc/BuildingEnergy-v0")   # BuildingEnergyEnv

Gymnasium's ``"module:id"`` form imports the module itself and then looks ``id`` up as it is
written, so ``gymnasium.make("instructmpc.gym:RobotWind-v0")`` needs an id without the
namespace: each environment is registered under both (``"instructmpc.gym:instructmpc/RobotWind-v0"``
works too).

- :mod:`.robot`: :class:`RobotWindEnv`, one robot-tracking episode of the runner;
- :mod:`.energy`: :class:`BuildingEnergyEnv`, a run of days of the energy experiment;
- :mod:`.spaces`: the context as ``gymnasium.spaces.Text`` and the checked action.
"""

from __future__ import annotations

from ..errors import require_extra

require_extra("gymnasium", "gym")

from gymnasium.envs.registration import register, registry  # noqa: E402  (after the extra's check)

from .energy import ALL_DAYS, BuildingEnergyEnv  # noqa: E402
from .robot import ACTION_BOUND, RobotWindEnv  # noqa: E402
from .spaces import clean_context, context_charset, context_space  # noqa: E402

__all__ = [
    "ACTION_BOUND",
    "ALL_DAYS",
    "ENV_IDS",
    "BuildingEnergyEnv",
    "RobotWindEnv",
    "clean_context",
    "context_charset",
    "context_space",
]

#: The registered ids and their entry points (each also without the ``instructmpc/`` namespace).
ENV_IDS: dict[str, str] = {
    "instructmpc/RobotWind-v0": "instructmpc.gym.robot:RobotWindEnv",
    "instructmpc/BuildingEnergy-v0": "instructmpc.gym.energy:BuildingEnergyEnv",
}


def _register() -> None:
    for env_id, entry in ENV_IDS.items():
        for name in (env_id, env_id.split("/", 1)[1]):
            if name not in registry:  # a reload would make gymnasium warn "Overriding environment"
                register(id=name, entry_point=entry)


_register()
