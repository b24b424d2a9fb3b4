"""hfmpc: quadrotor navigation by a volumetric harmonic field and a constrained predictive planner, as Zenoh services.

The checkout's top-level folders are its subpackages: `hfmpc.common` (libraries), `hfmpc.services` (daemons and
applications), `hfmpc.scenes` and `hfmpc.deploy` (package data, read through `hfmpc.common.resources`).
"""
