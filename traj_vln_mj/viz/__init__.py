"""What a person looks at after an episode: video captions, top-down maps, Rerun recordings.

- :mod:`traj_vln_mj.viz.caption`: the caption strip under each video frame;
- :mod:`traj_vln_mj.viz.topdown`: the top-down map (``map.png``, ``scene show``);
- :mod:`traj_vln_mj.viz.rerun_log`: ``episode.rrd`` (needs the ``viz`` extra, imported lazily).
"""
