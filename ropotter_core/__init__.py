"""RoPotter core library: simulated cell, robot, teleop, perception, estimator, policy, data, eval.

No web code lives here; every piece is usable and testable alone.
"""

__version__ = "0.1.0"
