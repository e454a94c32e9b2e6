"""Recordings as the contract (``RECORDING.md``) defines them: read, decode and write MCAP files.

The one public way to touch a recording, used by the ingest stage, ``calibrate``, the sample
generators and the tests:

* :mod:`recording.reader`: :class:`~recording.reader.McapRecording` streams messages from an intact
  or damaged MCAP file (indexed seeks when the summary is there, a sequential survey otherwise);
* :mod:`recording.decode`: contract messages of either encoding (ROS 2 CDR or JSON) to small typed
  records and arrays (RGB uint8, depth in mm), every error naming file, topic and frame;
* :mod:`recording.writer`: :class:`~recording.writer.RecordingWriter` writes contract recordings in
  either encoding (the sample, the tests, anyone hand-crafting a file).

Topic names and message types are contract data and live in :mod:`schemas.recording`.
"""
