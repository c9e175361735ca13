"""Console script ``mm_estimator_node``: the live node (:mod:`mm_estimator.ros.node`), or one line saying
that it needs rclpy (a ROS 2 install) when rclpy is not there, exit 2."""

from __future__ import annotations

import sys
from collections.abc import Sequence

from mm_estimator.cli.main import missing_dependency, missing_line


def main(argv: Sequence[str] | None = None) -> int:
    """Run the node; 2 with one line when rclpy or a ROS message package is missing."""
    try:
        from mm_estimator.ros import node  # noqa: PLC0415  rclpy: a missing ROS 2 is one line, not a traceback
    except ModuleNotFoundError as exc:
        if missing_dependency(exc) is None:
            raise
        print(missing_line('mm_estimator_node', exc), file=sys.stderr)
        return 2
    return node.main(argv)


if __name__ == '__main__':
    sys.exit(main())
