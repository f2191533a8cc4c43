"""The Zenoh bus: the session each service opens, its router, liveliness and the weights it publishes
(``transport``), and the per-role credentials and ACL files the router enforces (``credentials``)."""
