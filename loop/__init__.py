"""Vision and control together: the only package that imports both the measurement pipeline
(:mod:`stvision`) and the controllers (:mod:`controller`).

- :mod:`loop.vision_feedback` -- the controller's floor feedback measured from rendered
  camera frames through the live pipeline (``stvision simulate --feedback vision``);
- :mod:`loop.realtime` -- the closed loop paced by the wall clock and fed by the UDP
  feedback stream (``stvision control``);
- :mod:`loop.commands` -- the ``simulate`` and ``control`` subcommands.
"""
