"""avatar_client: the Python client of avatar-server's websocket protocol, version 1.

An async API over the wire codec (``avatar_server.wire``) and nothing else of
avatar-server -- no solver, no skeleton builder, no daemon::

    from avatar_client import AvatarClient

    async with AvatarClient.connect("ws://127.0.0.1:8765") as c:
        await c.subscribe()
        async for frame in c.frames():
            for pose in frame.avatars.values():
                print(pose.name, pose.posture_name, pose.world_positions()[0])

Modules: :mod:`.client` (the connection, frames, poses), :mod:`.kinematics` (pure FK
from a hello's skeleton), :mod:`.errors` (the exception tree).
"""

from .client import (
    POSTURE_NAMES,
    SENSOR_NAMES,
    STALE_AGE_MS,
    AvatarClient,
    AvatarPose,
    ClientStats,
    Frame,
    section_sizes,
)
from .errors import ClientError, Disconnected, ProtocolMismatch, ServerError
from .kinematics import Rig, forward_kinematics, quat_multiply, quat_rotate

__version__ = "0.1.0"

__all__ = [
    "POSTURE_NAMES", "SENSOR_NAMES", "STALE_AGE_MS", "AvatarClient", "AvatarPose", "ClientError", "ClientStats",
    "Disconnected", "Frame", "ProtocolMismatch", "Rig", "ServerError", "__version__", "forward_kinematics",
    "quat_multiply", "quat_rotate", "section_sizes",
]
