"""`gateway twin`: a read-only live web view of the crane, built beside the gateway, never in its run path.

    model    the pure part: MonitorView's decoding of the bus plus what a drawing needs (linkage from the rod
             extensions, workspace, trail, held line, rod rates, faults with text and recovery) -> a snapshot
    sources  the bus reader (any python-can interface), the log player (pause, seek, speed), the bench's tap
    server   the standard library's threaded HTTP server: page, /api/state, /api/events (SSE), token, 4xx
    app      the command-line glue for `gateway twin` and `gateway bench --twin`
    static/  the page (HTML, CSS, JS, no CDN): served by the package, works offline

`gateway run` never imports this package (cli.py imports it lazily for `gateway twin` and `bench --twin`).
"""
