"""``mm-estimator echo TOPIC``: print a topic's messages as ``ros2 topic echo`` does (YAML, ``---`` between).

Also the small rclpy message helpers the node and the player share: :func:`message_class` (a type
name such as ``nav_msgs/msg/Odometry`` to its rclpy class) and :func:`message_to_dict` (a message to
plain nested Python values, field order kept).
"""

from __future__ import annotations

import argparse
import array
import importlib
import math
import sys
import time
from typing import Any

import rclpy
import yaml
from rclpy.context import Context
from rclpy.executors import ExternalShutdownException
from rclpy.experimental.events_executor import EventsExecutor
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy


def message_class(type_name: str) -> Any:
    """'pkg/msg/Name' (or 'pkg/Name') -> the rclpy message class; ValueError naming the type if unknown."""
    parts = type_name.split('/')
    if len(parts) == 2:
        parts = [parts[0], 'msg', parts[1]]
    if len(parts) != 3 or not all(parts):
        raise ValueError(f'{type_name!r} is not a message type name like std_msgs/msg/String')
    pkg, kind, name = parts
    try:
        return getattr(importlib.import_module(f'{pkg}.{kind}'), name)
    except (ImportError, AttributeError) as exc:
        raise ValueError(f'message type {type_name} is not installed ({exc})') from exc


def message_types(type_names: Any) -> Any:
    """A ``types`` callable for :class:`~mm_estimator.io.outputs.OutputBuilder`: cached class look-up."""
    cache: dict[str, Any] = {}

    def lookup(name: str) -> Any:
        cls = cache.get(name)
        if cls is None:
            cls = cache[name] = message_class(name)
        return cls

    for name in type_names:
        lookup(name)
    return lookup


def message_to_dict(msg: Any) -> Any:
    """A message as nested dicts (field order of the definition), arrays as lists, numbers as Python numbers."""
    if hasattr(msg, 'get_fields_and_field_types'):
        return {
            name: message_to_dict(getattr(msg, name)) for name in msg.get_fields_and_field_types()
        }
    if isinstance(msg, (list, tuple, array.array)) or type(msg).__module__ == 'numpy':
        if hasattr(msg, 'tolist') and not isinstance(msg, (list, tuple)):
            msg = msg.tolist()
        if not isinstance(msg, list) and not isinstance(msg, tuple):
            return msg
        return [message_to_dict(v) for v in msg]
    if isinstance(msg, bytes):
        return list(msg)
    return msg


class _EchoDumper(yaml.SafeDumper):
    """YAML like ``ros2 topic echo``: block style, no key sorting, floats as Python prints them."""


def _float(dumper: yaml.SafeDumper, value: float) -> Any:
    if math.isnan(value):
        text = '.nan'
    elif math.isinf(value):
        text = '.inf' if value > 0 else '-.inf'
    else:
        text = repr(value)
    return dumper.represent_scalar('tag:yaml.org,2002:float', text)


_EchoDumper.add_representer(float, _float)


def format_message(msg: Any, no_arr: bool = False) -> str:
    """The YAML text of one message followed by ``---`` (``no_arr``: arrays as '<array of N>')."""
    data = message_to_dict(msg)
    if no_arr:
        data = _hide_arrays(data)
    text = yaml.dump(
        data,
        Dumper=_EchoDumper,
        default_flow_style=False,
        sort_keys=False,
        allow_unicode=True,
        width=10**9,
    )
    return text + '---'


def _hide_arrays(data: Any) -> Any:
    if isinstance(data, dict):
        return {k: _hide_arrays(v) for k, v in data.items()}
    if isinstance(data, list):
        return f'<array of {len(data)}>'
    return data


def field_of(msg: Any, path: str) -> Any:
    """msg.a.b for path 'a.b' (``--field``)."""
    for part in path.split('.') if path else ():
        msg = getattr(msg, part)
    return msg


# ----------------------------------------------------------------------------- the command


def discover_type(node: Any, topic: str, deadline: float | None) -> str | None:
    """The topic's type from the graph, waiting until a publisher appears (or the deadline passes)."""
    while deadline is None or time.monotonic() < deadline:
        types = {t for name, ts in node.get_topic_names_and_types() if name == topic for t in ts}
        if len(types) == 1:
            return types.pop()
        if len(types) > 1:
            raise ValueError(
                f'topic {topic} has publishers of several types {sorted(types)}; pass --type'
            )
        time.sleep(0.1)
    return None


def subscriber_qos(node: Any, topic: str) -> Any:
    """Reliable (and transient local) when every publisher offers it, as ``ros2 topic echo`` adapts."""

    infos = node.get_publishers_info_by_topic(topic)
    reliable = bool(infos) and all(
        i.qos_profile.reliability == ReliabilityPolicy.RELIABLE for i in infos
    )
    durable = bool(infos) and all(
        i.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL for i in infos
    )
    return QoSProfile(
        depth=100,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if durable else DurabilityPolicy.VOLATILE,
    )


def echo_topic(args: argparse.Namespace) -> int:
    """Print messages until --count or --timeout; 0 when --count messages (or until Ctrl-C) arrived."""

    context = Context()
    rclpy.init(context=context)
    node = rclpy.create_node('mm_estimator_echo', context=context, start_parameter_services=False)
    deadline = time.monotonic() + args.timeout if args.timeout > 0 else None
    received = [0]
    try:
        type_name = args.type_name or discover_type(node, args.topic, deadline)
        if type_name is None:
            print(
                f'echo: no publisher of {args.topic} appeared within {args.timeout} s',
                file=sys.stderr,
            )
            return 1
        cls = message_class(type_name)

        def show(msg: Any) -> None:
            if args.count and received[0] >= args.count:
                return
            received[0] += 1
            value = field_of(msg, args.field)
            if hasattr(value, 'get_fields_and_field_types'):
                print(format_message(value, args.no_arr), flush=True)
            else:
                print(
                    yaml.dump(
                        message_to_dict(value),
                        Dumper=_EchoDumper,
                        default_flow_style=False,
                        width=10**9,
                    )
                    .rstrip('\n')
                    .removesuffix('\n...')
                    + '\n---',
                    flush=True,
                )

        node.create_subscription(cls, args.topic, show, subscriber_qos(node, args.topic))
        executor = EventsExecutor(context=context)
        executor.add_node(node)
        while context.ok() and (not args.count or received[0] < args.count):
            if deadline is not None and time.monotonic() > deadline:
                print(
                    f'echo: timeout after {args.timeout} s ({received[0]} messages)',
                    file=sys.stderr,
                )
                return 1
            executor.spin_once(timeout_sec=0.1)
        return 0
    except ValueError as exc:
        print(f'echo: {exc}', file=sys.stderr)
        return 2
    except (KeyboardInterrupt, ExternalShutdownException):
        return 0
    finally:
        node.destroy_node()
        context.try_shutdown()
