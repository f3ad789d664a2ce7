"""flexarm_observer: the observer/controller of the flexible arm, without ROS.

Pure Python (numpy, scipy, mpmath). Modules:

* :mod:`.config` - :class:`~.config.ControllerParameters` from the ``observer`` section of a
  case file;
* :mod:`.linear_model` - the linear part, remainders and measurement of eqs (37)-(62);
* :mod:`.poles` - desired poles (eqs 72-76) and Bass-Gura gains (eqs 77-81) in extended precision;
* :mod:`.controller` - :class:`~.controller.ControllerDesign` and the sampled
  :class:`~.controller.Controller` (the object the ROS observer node wraps);
* :mod:`.unified` - the continuous closed loop :class:`~.unified.UnifiedLoop` (offline);
* :mod:`.simulation` - the offline closed loop (plant + controller) and its outputs;
* :mod:`.stability` - the linearised sampled loop and the critical sample period.

Equation numbers are the paper's; docs/model.md derives them and lists the corrections
of the OCR text.
"""
