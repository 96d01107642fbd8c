"""The learners of Algorithm 1 (NAF, DDPG) and their parts: networks, replay, exploration,
observation normalisation."""
