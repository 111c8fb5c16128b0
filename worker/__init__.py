"""The rlps PPO worker (``rlps worker``): nets, envs, ppo, worker loop, CLI.

``rlps.worker.ppo`` holds the algorithm; ``rlps.worker.worker`` the paper's
parameter-worker loop against an rlps server; ``rlps.worker.local`` a
single-process PPO with the same code, used as the wall-clock baseline.
"""
