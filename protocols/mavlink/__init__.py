"""Pure (sans-I/O) MAVLink layer: framing, flight-mode tables, setpoint masks and tlogs.

Nothing here opens a socket, reads a clock or starts a thread; bytes and timestamps are
arguments. The wire codec is pymavlink's generated MAVLink 2 code (``common`` dialect) used
as a pure encoder/decoder; framing and resynchronisation are ours (see :mod:`.codec`).

Modules:

- :mod:`.codec`: :class:`~.codec.Codec` (``encode``, ``receive_bytes``, ``receive_frames``,
  ``reset``) and the frame/bad-frame event types.
- :mod:`.modes`: PX4 ``custom_mode`` packing, ArduCopter mode numbers, HEARTBEAT
  ``base_mode`` flags, ``detect_autopilot`` and the DO_SET_MODE parameter mapping.
- :mod:`.setpoints`: ``POSITION_TARGET_TYPEMASK`` helpers, per-autopilot acceptance rules
  and the SET_POSITION_TARGET_LOCAL_NED encoder/validator.
- :mod:`.tlog`: ``.tlog`` record encoding, a writer and a resynchronising reader.
"""
