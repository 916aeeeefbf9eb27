"""Application layer: the ``dvi-slam`` CLI and the process entry points. It wires ``dvi_common`` (shared
data, geometry, transport), ``frontend`` and ``backend`` together; none of those imports this package."""
