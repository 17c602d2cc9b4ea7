"""Recording runs to MCAP, and what is made of a recording: a report, a replay, Foxglove's views.

- :mod:`~cic_swarm.record.mcapio`: the file — wire channels (one per Zenoh key, msgpack as sent) and derived
  channels (Foxglove's well-known schemas) written with ``mcap`` in zstd chunks; a reader that stops cleanly
  at the last complete chunk of a file whose writer was killed.
- :mod:`~cic_swarm.record.derive`: the derived channels (``foxglove.SceneUpdate``, JSON for the Plot panel)
  computed from wire messages, for the recorder and the live view alike.
- :mod:`~cic_swarm.record.recorder`: ``cic-swarm record`` (a subscriber like any monitor) and the in-process
  tap of ``sim --record``.
- :mod:`~cic_swarm.record.report`: summary.json, timeseries.npz and the figures from a recording alone.
- :mod:`~cic_swarm.record.replay`, :mod:`~cic_swarm.record.view`: republishing a recording; the live
  Foxglove WebSocket view.
"""
