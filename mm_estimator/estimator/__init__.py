"""The estimator: configured message streams in, bank steps out.  Shared by the node and offline replay.

By concept:

- :mod:`~mm_estimator.estimator.routing`: :class:`~mm_estimator.estimator.routing.Estimator`, which
  routes each message by topic to its streams' readers and the measurements to the bank, counts and
  rejects bad input, and offers the compiled paths (runs of one topic, the node's per-message path);
- :mod:`~mm_estimator.estimator.streams`: what flows through it (streams and their counters,
  measurements, processed results, batches of compiled steps) and the frame rule of a stream;
- :mod:`~mm_estimator.estimator.history`: the history of applied measurements and the roll-back for
  late ones;
- :mod:`~mm_estimator.estimator.orientation`: an orientation source's buffer of recent orientations;
- :mod:`~mm_estimator.estimator.checks`: the start-up checks of a configuration (refusals and warnings).
"""
