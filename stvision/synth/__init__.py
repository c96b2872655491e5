"""Synthetic shake-table scenes with exact ground truth.

- :mod:`stvision.synth.optics` -- planar image formation (exact distortion, pixel-area
  integration).
- :mod:`stvision.synth.motion` -- table records (synthetic or CSV) and the two-storey shear
  frame, with exact velocities and accelerations.
- :mod:`stvision.synth.scene` -- :class:`~stvision.synth.scene.SceneSpec` (the scene's
  description) and :class:`~stvision.synth.scene.Scene` (prepared renderer;
  ``render(t_start_s, positions)`` draws one frame from caller-supplied positions).
- :mod:`stvision.synth.render` -- :class:`~stvision.synth.render.SynthSource`,
  :func:`~stvision.synth.render.iter_frames` and :func:`~stvision.synth.render.render_scene`
  (the ``stvision synth`` folder).

Imports are not re-exported here so that ``import stvision.synth`` stays light.
"""
