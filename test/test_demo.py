"""The demos (make demo, make demo-replay) find the bundled bag and parameters from the package."""

from __future__ import annotations

from mm_estimator.demo import live, replay_demo


def test_demo_defaults_point_at_the_bundled_files():
    for module in (live, replay_demo):
        assert (module.ROOT / 'bags' / 'maneuver' / 'metadata.yaml').is_file()
        assert (module.ROOT / 'config' / 'maneuver.yaml').is_file()


def test_live_lines_fit_the_terminal():
    import numpy as np

    names = ('cv', 'ct_left', 'ct_right')
    p = np.array([0.2, 0.7, 0.1])
    for width in (40, 80, 120, 200):
        line = replay_demo.live_line(123.4, names, p, 'ct_right <-', width)
        assert len(line) < width, (width, line)
        assert line.startswith('t= 123.4 s ')
        assert width < 80 or line.endswith('true: ct_right <-')  # nothing cut from 80 columns on
    line = replay_demo.live_line(1.0, names, p, 'ct_left', 80)
    assert '*ct_left' in line and ' cv ' in line and line.endswith('true: ct_left')  # best marked
    assert '█' in line and '░' in line


def test_live_view_redraws_on_a_terminal_and_prints_lines_when_piped():
    import io

    class Tty(io.StringIO):
        def isatty(self) -> bool:
            return True

    piped, tty = io.StringIO(), Tty()
    for stream in (piped, tty):
        view = replay_demo.LiveLine(stream)
        view.show('one')
        view.show('two')
        view.show('switch', keep=True)
        view.show('three')
        view.done()
    assert piped.getvalue() == 'one\ntwo\nswitch\nthree\n'
    assert tty.getvalue() == '\rone\x1b[K\rtwo\x1b[K\rswitch\x1b[K\n\rthree\x1b[K\n'
