"""The RL half of `baselines`: adapters between the platoon env and RL libraries.

Nothing here is imported by the env or by the controllers; each module imports its RL library
(stable-baselines3, Ray RLlib, TorchRL/BenchMARL) itself, so that the controllers and the env
run without any of them.
"""
