"""Synthetic shake-table scenes with exact ground truth.

- :mod:`stvision.synth.optics` -- planar image formation (exact distortion, pixel-area
  integration).
- :mod:`stvision.synth.motion` -- table records (synthetic or CSV) and the two-storey shear
  frame, with exact velocities and accelerations.
- :mod:`stvision.synth.spec` -- :class:`~stvision.synth.spec.SceneSpec` (the scene's
  description: camera, layout, tags, patches, :class:`~stvision.synth.spec.MotionSpec`).
- :mod:`stvision.synth.textures` -- the scene's tag, patch, occluder and background textures.
- :mod:`stvision.synth.scene` -- :class:`~stvision.synth.scene.Scene` (prepared renderer;
  ``render(t_start_s, positions)`` draws one frame from caller-supplied positions); it
  re-exports the spec's names.
- :mod:`stvision.synth.render` -- :class:`~stvision.synth.render.SynthSource`,
  :func:`~stvision.synth.render.iter_frames` and :func:`~stvision.synth.render.render_scene`
  (the ``stvision synth`` folder).
- :mod:`stvision.synth.tagscene` -- a small tag scene with known truth for testing and
  benchmarking trackers (:class:`~stvision.synth.tagscene.TagScene`).
- :mod:`stvision.synth.calibration` -- views of calibration boards with known truth
  (:func:`~stvision.synth.calibration.render_view`,
  :func:`~stvision.synth.calibration.random_poses`).

Nothing in :mod:`stvision.track`, :mod:`stvision.estimate` or :mod:`stvision.pipeline`
imports this package (the renderers are independent of what they test).

Imports are not re-exported here so that ``import stvision.synth`` stays light.
"""
