"""Paper III: hierarchical explicit MPC of Freeze-form Extrusion Fabrication (the ram extruder).

:mod:`~experiments.paper3.weights` the NMPC's weights by the paper's procedure (``hil build
weights``); :mod:`~experiments.paper3.empc` the explicit MPC, the NMPC on a grid and its networks
(``hil build empc``, ``hil bench empc``); :mod:`~experiments.paper3.run` the dash lines and their
figures (``hil run dashline``); :mod:`~experiments.paper3.report` Fig. 9-11 (``hil report
dashline``, ``hil demo dashline``)."""
