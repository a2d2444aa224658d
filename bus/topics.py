"""Topic names, their message types, and the key `locokit/<robot_id>/<topic>`."""

from __future__ import annotations

from bus.errors import ConfigError
from bus.messages import (
    AttackFrame,
    Event,
    GroundTruth,
    Heartbeat,
    ImuSample,
    JointCommand,
    ModeRequest,
    OperatorRequest,
    Perturbation,
    SensorFrame,
    StateEstimate,
    Status,
    TickRecord,
    TwistCommand,
)

# Frozen registry: each topic has exactly one message type.
TOPICS: dict[str, type] = {
    "sensors": SensorFrame,
    "imu": ImuSample,
    "joint_command": JointCommand,
    "truth": GroundTruth,
    "state": StateEstimate,
    "twist": TwistCommand,
    "mode": ModeRequest,
    "heartbeat": Heartbeat,
    "operator": OperatorRequest,
    "status": Status,
    "tick": TickRecord,
    "events": Event,
    "attack": AttackFrame,
    "attack/applied": AttackFrame,
    "perturbation": Perturbation,
}

PREFIX = "locokit"


def key(robot_id: str, topic: str) -> str:
    """The bus key of a topic, e.g. key("a1", "sensors") == "locokit/a1/sensors"."""
    if topic not in TOPICS:
        raise ConfigError(f"topic: expected one of {sorted(TOPICS)}, got {topic!r}")
    if not robot_id or "/" in robot_id or "*" in robot_id:
        raise ConfigError(f"robot_id: expected a non-empty name without '/' or '*', got {robot_id!r}")
    return f"{PREFIX}/{robot_id}/{topic}"


def split_key(bus_key: str) -> tuple[str, str]:
    """(robot_id, topic) of a key; raises ConfigError for a key outside the contract."""
    parts = bus_key.split("/", 2)
    if len(parts) != 3 or parts[0] != PREFIX or parts[2] not in TOPICS:
        raise ConfigError(f"bus key: expected '{PREFIX}/<robot_id>/<topic>', got {bus_key!r}")
    return parts[1], parts[2]


def message_type(bus_key: str) -> type:
    return TOPICS[split_key(bus_key)[1]]
