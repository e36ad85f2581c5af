"""Paper I: hierarchical optimal contour control of the table-top CNC.

:mod:`~experiments.paper1.run` the cases and one run (``hil run contour``), its metrics from the
record; :mod:`~experiments.paper1.report` the cases as figures (``hil report contour``, ``hil demo
contour``)."""
