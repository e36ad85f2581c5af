"""Paper II: hierarchical force-position control of micro end milling on the table-top CNC.

:mod:`~experiments.paper2.forces` the force reading; :mod:`~experiments.paper2.identify` the force
model (``hil identify milling``); :mod:`~experiments.paper2.run` the cases and one run (``hil run
milling``); :mod:`~experiments.paper2.report` the report (``hil report milling``)."""
