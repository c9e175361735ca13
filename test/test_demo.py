"""The demos (make demo, make demo-replay) find the bundled bag and parameters from the package."""

from __future__ import annotations

from mm_estimator.demo import live, replay_demo


def test_demo_defaults_point_at_the_bundled_files():
    for module in (live, replay_demo):
        assert (module.ROOT / 'bags' / 'maneuver' / 'metadata.yaml').is_file()
        assert (module.ROOT / 'config' / 'maneuver.yaml').is_file()
