"""The cofuse recording: an open folder format for RSS runs, written by hand, by an importer or by
a recorder, and read strictly.

A recording is a folder (docs/recording-format.md is the specification users write against):

    site.toml            the site (shared/site.py, the schema of the live site file too)
    rss.csv              t_ns,receiver,transmitter,rss_dbm[,beacon_seq]
    attitude.csv         optional: t_ns,node,roll,pitch,yaw
    truth.csv            optional: t_ns,target,x,y[,z]    (target = a formation or a mobile node)
    model.json           optional: the path-loss model (the wire PathLossModelMsg as JSON)
    model-updates.jsonl  optional: models published during the run, one JSON object a line, each
                         in force from its valid_from_ns (its t_ns without one)

Loading is strict because a tracker fed a silently misread file gives confident wrong answers:
every problem raises RecordingError naming the file, the line and the column (CSV) or the key
(TOML/JSON). The writer prints floats in a form that round-trips float64 exactly (`repr` in the
CSV tables, msgspec's encoder in site.toml and the JSON files), so a run recorded live and
tracked offline sees bit-identical inputs.

One module a job; import a name from the module that defines it (this package re-exports
nothing, so each name has one import path):

    files.py        the folder's file names, the limits of its values, RecordingError
    site_file.py    site.toml parsed strictly, errors at the key's line
    model_file.py   model.json and model-updates.jsonl lines: ModelFile, parse/format/load
    table.py        one CSV table read strictly (header, typed cells, times in order)
    reader.py       load_recording: the folder checked against its site, as columns and tracks
    to_messages.py  a loaded recording as the RssBatch messages a live gateway would publish
    writer.py       RecordingWriter: a folder written row by row with exact floats
"""
