"""Episode dataset schema: the contract between the recorder, replay, training and evaluation.

Store: zarr in the DP3 / Diffusion Policy ReplayBuffer layout, so their tooling opens it:
``data/<key>`` arrays concatenated over episodes along axis 0 and ``meta/episode_ends`` (int64, the
exclusive end row of each episode). Rows of ``data/`` are control ticks (25 Hz). Observation fields
hold the latest merged observation at that tick; ``obs_fresh`` marks the ticks where a new one
arrived (about once per wheel revolution), which are the policy's training samples: the observation
at a fresh tick and the actions of the next ``ACTION_HORIZON`` ticks.

Streams at other rates (raw camera frames, merged observations) live in their own groups with their
own ``*_episode_ends``; the recorder documents them. Metadata is in the root attributes.
"""

SCHEMA_VERSION = 1

N_POINTS = 1024  # merged cloud after farthest point sampling
CS_SIZE = 256  # RoPotter-2D cross-section: fixed size, padded, with a mask
MESH_SIZE = 512  # RoPotter-Mesh vertices: fixed size, padded, with a mask
STATE_DIM = 9  # finger position (3, m, wheel frame) + continuous 6D rotation (6)
ACTION_DIM = 9  # target finger pose, same layout as the state
ACTION_HORIZON = 8  # actions per chunk
CONTROL_HZ = 25.0

# data/<key>: shape per row, dtype
TICK_KEYS: dict[str, tuple[tuple[int, ...], str]] = {
    "t": ((), "float64"),  # cell/hardware monotonic clock, s
    "state": ((STATE_DIM,), "float32"),
    "action": ((ACTION_DIM,), "float32"),
    "joint_q": ((7,), "float32"),
    "wheel_angle": ((), "float32"),  # perceived, unwrapped, rad
    "obs_fresh": ((), "bool"),
    "point_cloud": ((N_POINTS, 3), "float32"),
    "cross_section": ((CS_SIZE, 2), "float32"),  # (x, z), m
    "cross_section_mask": ((CS_SIZE,), "bool"),
    "mesh_vertices": ((MESH_SIZE, 2), "float32"),  # (x, z), m
    "mesh_mask": ((MESH_SIZE,), "bool"),
}

INPUT_SOURCES = ("gamepad", "keyboard", "browser", "expert", "policy")
