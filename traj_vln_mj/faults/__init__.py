"""The fault suite: ``python -m traj_vln_mj.faults`` (see :mod:`traj_vln_mj.faults.__main__`).

:mod:`~traj_vln_mj.faults.scenarios` names the conditions and their thresholds,
:mod:`~traj_vln_mj.faults.suite` runs them through eval's runner,
:mod:`~traj_vln_mj.faults.conditions` changes a built world for one,
:mod:`~traj_vln_mj.faults.report` writes the table, ``faults.json``, ``faults.md``,
``faults.png``; :mod:`~traj_vln_mj.faults.episodes` authors the doorway and sharp-turn episodes.
"""
