"""Readers of raw data into ``data_prep.raw.RawScene``: Argoverse 2 motion-forecasting folders
(``argoverse2``), AV2 sensor logs converted to A2 folders (``av2_sensor``), and Waymo Open Motion
TFRecords (``womd``, with ``tfrecord`` framing and the ``womd_proto`` schema)."""
