"""Corpus replay on Dask: every recorded log through the pipeline, one task per log.

    discover   which files the INPUTS name (files, directories, globs)
    keys       what identifies a result: input sha256, config hash, rtrate version
    task       one log: replay, compress the outputs, summarise (no Dask here)
    run        `rtrate corpus run`: the cluster, the tasks, resuming, the table
    table      the row schema; Parquet (pyarrow) and CSV
    diff       `rtrate corpus diff`: per log, what changed between two runs
    report     `rtrate corpus report`: the fleet summary and its plot
    progress   the progress bar
    deps       dask and pyarrow (the ``corpus`` extra), imported only when a command runs
"""
