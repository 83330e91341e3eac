# CAN layer (bus/) settings: defaults of `press busload`, `press hub`,
# `press record` and the E2E receivers.  Validated by bus/config.py
# (BUS_SCHEMA); command-line options override these values.
# The message set itself (identifiers, lengths, cycle times, E2E data ids) is
# config/press.dbc; the encoder resolution is config/press.yaml
# (crank_encoder.pulses_per_rev).

dbc: press.dbc                 # relative to this file

busload:
  bitrate: 1000000             # bit/s, classic CAN
  crank_speed_rpm: 20.0        # paper: 20 rpm -> 3,333 crank pulses/s
  control_divider: 1           # N: interrupt + its two loop frames every N pulses (paper: 1)
  dividers: [1, 2, 3, 4, 5, 6] # the "where each N stands" table
  # Warn above this share of the bus (a common design rule keeps classic CAN
  # under 70 % so that error frames and retransmissions still fit).
  warn_utilisation: 0.70
  # Queuing jitter per message (us) for the response-time analysis; a message
  # not listed has none.  E.g. ServoCommand: the spread of the ISR time.
  jitter_us: {}
  # Worst time from the sensor frame's reception to the command being queued
  # (the controller's ISR; firmware reports it as ControllerTiming.IsrTimeWorst).
  # Used by the loop chain: pulse -> SensorFrame -> ISR -> ServoCommand received.
  isr_us: 0.0

hub:
  host: 127.0.0.1              # loopback only unless told otherwise
  port: 29536                  # socketcand's default port
  queue_frames: 65536          # per-client backlog before frames are dropped (counted)
  # After answering a client's `< rawmode >`, hold its frames this long so
  # that `< ok >` arrives alone (python-can's client compares the whole first
  # read with "< ok >"); frames are queued, not lost.
  settle_s: 0.1
  stats_interval_s: 10.0       # `press hub` prints counters this often (0: only at exit)

record:
  flush_interval_s: 0.5        # log writers are flushed at least this often

e2e:
  max_delta_counter: 2         # counter jump still OK_SOME_LOST (1 lost frame)
  n_valid: 3                   # VALID after this many good frames in a row
  m_errors: 3                  # INVALID at this many errors ...
  window: 10                   # ... among the last this many checks
