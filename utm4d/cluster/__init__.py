"""The hub sharded by airspace tiles over NATS JetStream (``utm4d cluster``, ``serve --bus``).

Modules, imports flowing one way (each imports only those above it, and :mod:`utm4d.hub`):

- :mod:`~utm4d.cluster.tiles`: tile geometry, the halo, rendezvous owners, the pair decider (pure);
- :mod:`~utm4d.cluster.bus`: the NATS connection, buckets, streams, subjects, shared records;
- :mod:`~utm4d.cluster.leases`: membership heartbeats and tile claims in JetStream KV;
- :mod:`~utm4d.cluster.shared`: the hub over the shared state (what both roles mirror);
- :mod:`~utm4d.cluster.gateway`: the gateway role (drone links, read API, live page);
- :mod:`~utm4d.cluster.monitor`: the monitor role (tiles, the cycle, revisions);
- :mod:`~utm4d.cluster.launcher`: ``utm4d cluster`` and the role entry point;
- :mod:`~utm4d.cluster.load`: the cluster's load test.

See docs/cluster.md.
"""
