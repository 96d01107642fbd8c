"""What `jaxnaf-train --list-envs` prints, without building a task: building one loads its
MJX model and traces its reset (1-3 s a task, ~25 s for all of them). Each row is checked
against the task `envs.make` builds (tests/test_envs.py), so it cannot drift.

name: (obs size, action size, default horizon T, whether an episode can end early)

`default_episodes(name)`: a run's training length where --episodes is not given.
"""

CATALOG = {
    "ant": (27, 8, 1000, True),
    "canada2d": (16, 2, 150, False),
    "cartpole_swingup": (5, 1, 250, False),
    "gripper": (19, 4, 150, False),
    "gripper_mobile": (21, 5, 200, False),
    "gripper_single": (19, 4, 150, False),
    "halfcheetah": (17, 6, 1000, False),
    "hopper": (11, 3, 1000, True),
    "humanoid": (244, 17, 1000, True),
    "inverted_double_pendulum": (8, 1, 1000, True),
    "inverted_pendulum": (4, 1, 1000, True),
    "lqr": (4, 2, 50, False),
    "peg": (11, 3, 100, False),
    "pusher": (23, 7, 100, False),
    "reacher": (11, 2, 50, False),
    "reacher3": (13, 3, 100, False),
    "reacher3_single": (13, 3, 100, False),
    "reacher_single": (11, 2, 50, False),
    "swimmer": (8, 2, 1000, False),
    "swimmer6": (19, 6, 500, False),
    "walker2d": (17, 6, 1000, True),
}

# Training length (episodes of T steps) where --episodes is not given: enough for the
# short tasks to learn, DEFAULT_EPISODES_OTHER for the rest.
DEFAULT_EPISODES = {"inverted_pendulum": 60, "inverted_double_pendulum": 100, "reacher": 400,
                    "reacher_single": 200, "pusher": 300, "lqr": 100}
DEFAULT_EPISODES_OTHER = 200


def default_episodes(name: str) -> int:
  return DEFAULT_EPISODES.get(name, DEFAULT_EPISODES_OTHER)
