"""flowkit: SurgFlow object-centric contact flow from stereo surgical video.

Layout: ``io/`` (stereo recordings), ``calib/`` (stereo calibration and rectification), ``etl/`` (the
staged, cached extraction pipeline, one module per stage), ``dataset/`` (LeRobot v3.0 writer/reader),
``model/`` and ``train/`` (flow-matching contact-flow generator), ``control/`` (contact gating and
contact-weighted rigid fit), ``robots/`` (embodiment adapters), ``sim/`` (pybullet backend),
``viz/`` (all rerun logging) and ``cli/`` (the thin typer CLI).
"""

__version__ = "0.1.0"
