"""Per-formation tracking shared by the live fuser (`cofuse fuse`) and `cofuse track`: readings
grouped into epochs (rounds.py), attitude nearest in time (attitude.py, assembler.py), the
path-loss model in force (schedule.py, measurement.py), and one EKF track per formation
(formation.py, started and recovered by start.py), built from one settings file (settings.py,
pipeline.py). No transport code: the live fuser feeds it decoded messages in arrival order, `cofuse
track` feeds it a recording in time order, and both get the same estimates from the same
inputs, bit for bit, because every choice here is a function of message time, never of when a
message happened to arrive (see `EpochAssembler` for attitude, `ModelSchedule` for models).

The loop, in either program:

    assembler = EpochAssembler(formation, nodes, rn_names, attitude_buffer, grouping)
    tracker = FormationTracker(settings, rn_positions, body_offsets, path_loss, bias)
    for message in messages:                      # in message-time order
        if attitude:  attitude_buffer.add(node, t_ns, roll, pitch, yaw)
                      epochs = assembler.release(t_ns)   # the attitude clock
        if model:     models.add(model, model.in_force_from_ns)
        if rss batch: epochs = assembler.add(batch)
        for epoch in epochs:
            model = models.at(epoch.t_ns)         # None: no model yet, the epoch is dropped
            tracker.use_model(model, rn_names, nodes)
            estimate = tracker.step(epoch)        # None when dropped
    for epoch in assembler.flush(): ...

Optional cooperation between formations (beyond the paper): `joint_link_update` fuses an RSS
reading between mobile nodes of two different formations into both tracks (links.py).

The live fuser fuses the epochs of all its formations together: `step_many` advances every
formation with a ready epoch in one stacked BatchedEngine update, bit for bit what `step` gives.
"""
