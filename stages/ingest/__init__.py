"""Ingest stage: MCAP recording -> episodes of paired RGB-D frames with robot joints at colour stamps.

Implements ``../shared/contract/RECORDING.md`` (MCAP topics, time rules, episodes):

* ``scan_episodes(path)`` finds the episodes of a file from its ``/episode`` markers.
* ``ingest_episode(span, ...)`` streams one episode: colour (raw ``rgb8``/``bgr8`` or compressed
  ``jpeg``/``png``), depth (``16UC1`` mm or ``32FC1`` m, -> uint16 mm), joint states; pairs colour
  and depth by equal stamps (within 1 ms), maps every encoder reading to robot joints and gripper
  width, then interpolates them linearly at each colour stamp. Frames that cannot be completed
  are dropped and counted by reason.
* ``read_reference(path)`` reads the depth (and optionally colour) frames of ``reference.mcap``.

Both message encodings (ROS 2 CDR and JSON) are read; time is ``header.stamp`` where a message
has a header, else its log time. Files are never loaded whole: an indexed file is read through
its chunk index restricted to the episode's time window, others front to back.

Files, one job each:

* ``scan``: :func:`scan_episodes` (the ``/episode`` markers).
* ``episode``: :func:`ingest_episode`, one pass over the messages (collect), then assembly.
* ``reference``: :func:`read_reference`.
* ``rules``: the contract's checks: required topics and types, which colour topic, per-topic time
  order, one image size per topic, intrinsics that match the images.
* ``pairing``: colour <-> depth pairing by stamp, and the block frame store.
* ``joints``: encoder columns, which readings bracket a frame, interpolation at colour stamps,
  raw-encoder statistics.
* ``open``: opening a recording, falling back to a sequential read when its index lies.

Decisions where the contract is silent (also in the docstrings of the files):

* ``/episode``: a second ``start`` before ``stop``, a ``stop`` without ``start``, a ``start`` never
  stopped, a zero-length span and unknown commands are ``InputError`` (the rig's markers are
  ambiguous; we do not guess). Commands are matched after stripping whitespace, case-insensitive;
  ``start:<task>`` takes the text after the first ``:`` (stripped; empty means the default task).
* A span is ``start <= stamp <= stop``. A colour frame exactly at a joint reading's stamp is
  bracketed by that reading alone (gap 0); otherwise the readings just before and just after it
  must be at most ``max_joint_gap_ms`` apart (inclusive).
* If both colour topics carry messages, the raw one is used (lossless).
* Equal stamps twice on a topic: the later message is ignored, whatever it holds (a colour one
  counts as the drop ``duplicate_stamp``; joint and depth ones are counted per topic in
  ``encoder_stats['duplicate_stamps']``); a stamp *smaller* than the previous one is ``InputError``.
  For encoders this keeps the reading the rig stamped first: a re-sent message repeats it, and
  two different readings at one instant cannot both be right (averaging would invent a third).
* ``salvage=True`` converts what precedes damage in a truncated or corrupt file; frames that the
  damage left incomplete, plus (when the span's ``stop`` is known) the colour frames the lost tail
  would have held at the observed frame rate, are counted in ``drops['truncated']`` and in
  ``frames_in``; ``encoder_stats['truncated']`` says where the data ends. In salvage mode a
  joint reading with NaN is skipped and counted (``encoder_stats[arm]['nan_readings']``) instead
  of raising.
"""

from stages.ingest.episode import ingest_episode
from stages.ingest.reference import read_reference
from stages.ingest.scan import scan_episodes

__all__ = ["scan_episodes", "ingest_episode", "read_reference"]
