"""Recognise, then grasp: does the crowd's grasp database make the simulated PR2 pick objects up?

``crowdgrasp grasp-eval`` (``python -m bench.grasp_eval``) is a client of the platform, one job per module:

- :mod:`.rig`: the sim rig, the robot's own part (placing, the Kinect capture, IK reachability, execution);
- :mod:`.crowd`: the scripted crowd, whose successful picks become grasp records;
- :mod:`.platform`: the platform (``crowdgrasp serve --no-bridge`` on the run's data folder, or ``--api URL``):
  the crowd's records imported, the models built through ``POST /model-builds``, every grasp from
  ``POST /api/v1/recognitions`` and every outcome to ``POST /models/{id}/grasp-outcomes`` (robot token);
- :mod:`.trials`: each placement captured, segmented, recognised over HTTP, and the first reachable
  returned grasp executed, beside two baselines on the same placement;
- :mod:`.report`: the success table and the ``--json`` document;
- :mod:`.cli`: the command.
"""
