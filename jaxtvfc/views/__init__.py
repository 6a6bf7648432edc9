"""What the CLI shows, as a library layer (host side: reads results, never traced).

The layer between the command line and the numbers (``jaxtvfc.cli`` > ``jaxtvfc.analysis`` >
``jaxtvfc.views`` > ``jaxtvfc.sensitivity`` in ``[tool.importlinter]``): it reads the tables a
sweep, a sensitivity sweep, ``paper`` or ``run`` wrote and draws or prints them; it imports the
layers below it and never the host-side studies of :mod:`jaxtvfc.analysis`.

* :mod:`~jaxtvfc.views.table`: aggregate tables of a sweep (``jaxtvfc table``);
  :mod:`~jaxtvfc.views.rows`: the ``--where`` row filters and derived columns;
* :mod:`~jaxtvfc.views.heatmap` (``jaxtvfc heatmap``), :mod:`~jaxtvfc.views.lines`
  (``jaxtvfc plot line``), :mod:`~jaxtvfc.views.triangle` (``jaxtvfc triangle``),
  :mod:`~jaxtvfc.views.overview` (the figure of ``jaxtvfc run``),
  :mod:`~jaxtvfc.views.sensitivity_plots` and :mod:`~jaxtvfc.views.calibration_plots` (the
  figures of the sensitivity and calibration commands); :mod:`~jaxtvfc.views.figure`: what they
  share (labels, axes of swept keys, saving as PNG + PDF);
* :mod:`~jaxtvfc.views.report` (``jaxtvfc report``) with its markup (:mod:`~jaxtvfc.views.markup`);
* :mod:`~jaxtvfc.views.style`: the one matplotlib style of every figure.

Importing a module of this layer has no global effect: the style is applied to matplotlib when
the first figure is drawn (:func:`jaxtvfc.views.style.ensure_applied`).
"""
