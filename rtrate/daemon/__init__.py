"""The live daemon, ``rtrate run``: the pure pipeline between a python-can bus and systemd.

    bus.py      open (kernel receive filters, ignore_config=True), receive, send with
                bounded retries, fault classification (errno → what to do)
    service.py  the main loop and the lifecycle: READY/WATCHDOG/STATUS/STOPPING, idle ticks,
                reopen with backoff, reload
    runtime.py  what the loop is built from: clock, loop timing, taps (fakes in tests)
    state.py    counters, the systemd status line, backoff, log throttling, error budget
    signals.py  SIGTERM/SIGINT/SIGHUP handlers that only set flags
    cli.py      ``rtrate run`` and ``rtrate demo`` argument handling
    demo.py     ``rtrate demo``: simulator → virtual bus → daemon → logs, CSV, accuracy, plot
    display.py  the demo's one-line live display

One thread does everything in ``rtrate run``: it blocks in ``bus.recv(timeout)``, feeds each
frame to ``Pipeline.process`` (which advances the periodic outputs to the frame's receive
timestamp, exactly as replay does), and on a receive timeout calls ``Pipeline.advance`` with
the receive clock held back by ``timing.max_skew_s`` so that an idle tick never overtakes a
frame already stamped by the kernel. Every error is raised in that thread and handled there.
"""
