"""Trained policies on a robot: :mod:`~mvp_tr.deploy.policies` (find, check and load them as actors),
:mod:`~mvp_tr.deploy.loop` (one episode at the robot's rate, the operator's keys),
:mod:`~mvp_tr.deploy.operator_eval` (the paper's protocol with success from a key press),
:mod:`~mvp_tr.deploy.run` (what ``recipes.deploy`` runs) and :mod:`~mvp_tr.deploy.record`
(demonstrations recorded on the robot)."""
