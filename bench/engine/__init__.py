"""The link engine: the process that owns the OBC link.

Process structure (one bench session)::

    bench (UI or CLI)  --requests-->  link engine (python -m bench.engine)  --serial/pty-->  OBC
        client           <--replies, events, status--                                   (or sim-obc,
        (EngineClient)   <==telemetry ring (mmap)==                                      its child)

* The **client** is the terminal UI or a CLI command. It sends requests (open, configure, run a
  test, stop, E-STOP, reset, notes, close) over a Unix socket pair and reads the telemetry from
  a memory-mapped ring at its own pace. It analyses the runs and writes results.json.
* The **engine** (``bench.engine.server``) owns the serial port and everything that must stay
  on time: the link's reader and heartbeat threads, setpoint streaming (the whole waveform is
  handed over: no setpoint crosses the socket), the fin's return to rest, the recorder's writer
  thread, the host stall monitor. Nothing a client does can hold these up: a client frozen with
  SIGSTOP, blocked holding its GIL, or drawing a large screen delays only its own view. A client
  that goes away (quit, crash, kill -9) is a Stop: the fin is brought back to rest, disarmed, and
  the recording completed.
* The **embedded emulator** (``sim-obc --pty``) is the engine's child, tied to it by a stdin
  lifeline, so it never outlives it.

E-STOP is written to the OBC by the engine's receiving thread as soon as the request arrives;
a DISARM is never written after it (one lock), so only the operator's Reset releases the latch.
"""
