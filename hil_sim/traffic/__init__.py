"""The traffic of the platoon: background HV profiles, the stochastic human leader, lagged follower
dynamics, the world that steps them, and the paper's measures of effectiveness on its trajectories.

Numpy only (scipy is imported lazily by one metric); the package root re-exports the world's public names.
"""
