"""The node's own parameters (``node.*``, declared in :data:`mm_estimator.config.schema.NODE`)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from mm_estimator.config.schema import NODE, ConfigError

NODE_DEFAULTS: dict[str, Any] = {NODE.full_name(p.name): p.default for p in NODE.parameters}
"""Every node parameter's full name and default (what the node declares before reading a file)."""


@dataclass(frozen=True)
class NodeOptions:
    """The validated ``node.*`` parameters."""

    sensor_timeout: float
    reliability: str
    depth: int | None
    """None: the profile's own depth (SensorDataQoS keeps 5) when ``node.qos.depth`` is not set."""
    output_depth: int
    executor: str
    lifecycle: bool
    diagnostics_period: float
    backward_jump_reset: float
    nis_window: int
    history_length: float = 0.0
    publish_reapplied: bool = False


def node_options(flat: Mapping[str, Any]) -> NodeOptions:
    """Validate the ``node.*`` parameters of a flat dict (defaults from the schema); ConfigError."""
    unknown = sorted(k for k in flat if k.startswith(NODE.prefix) and k not in NODE_DEFAULTS)
    if unknown:
        raise ConfigError(
            f'unknown parameters {unknown}; the node parameters are {sorted(NODE_DEFAULTS)}'
        )
    values = {}
    for p in NODE.parameters:
        full = NODE.full_name(p.name)
        values[p.name] = p.coerce(full, flat[full]) if full in flat else p.default
    if values['history_length'] > values['backward_jump_reset']:
        raise ConfigError(
            f'parameter node.history_length ({values["history_length"]} s) must not exceed '
            f'node.backward_jump_reset ({values["backward_jump_reset"]} s): a measurement that late '
            'resets the bank'
        )
    return NodeOptions(
        sensor_timeout=values['sensor_timeout'],
        reliability=values['qos.reliability'],
        depth=values['qos.depth'] if 'node.qos.depth' in flat else None,
        output_depth=values['qos.output_depth'],
        executor=values['executor'],
        lifecycle=values['lifecycle'],
        diagnostics_period=values['diagnostics_period'],
        backward_jump_reset=values['backward_jump_reset'],
        nis_window=values['nis_window'],
        history_length=values['history_length'],
        publish_reapplied=values['publish_reapplied'],
    )
