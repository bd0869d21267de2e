"""Live input: a WebSocket endpoint that other processes stream RGB-D frames into (``server``), the bounded queue
between it and the mapper (``queue``), the wire protocol (``protocol``, docs/ingest_protocol.md) and a small
synchronous client for robot scripts (``client``)."""
