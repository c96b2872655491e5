# Targets for the recorded four-storey building-model video (582 frames, 1300 x 2046 px; see datasets/README.md).
# 28 dark-dot targets, seven per floor, floor1 = lowest (y ~ 1905) to floor4 = top (y ~ 455);
# d1..d7 from left to right. Centres: the tracker's dark-dot fit (darkness-weighted centroid,
# stvision.track.dot.fit_dot, 85 px window) on frame IMG00001.jpg, started at the README's
# approximate centres. Names share a prefix per floor (floor3_...), which the tracker uses to
# search a floor's dots as one rigid group.
# No reference tag. scale_mm_per_px is NOMINAL (1.0): nothing of known size lies in the plane
# of the dots (the dot and sticker sizes and their spacing are not documented), so outputs
# are in pixel-equivalents; replace it with a measured value (e.g. the physical spacing of
# two dots divided by their pixel distance, ~160 px here) for millimetres.
description: >-
  Four-storey building model shaken by hand (chulminy/Vision_Based_Vibration_Measurement);
  28 dark dots; scale_mm_per_px is nominal (1.0, i.e. results in pixel-equivalents).
family: tag36h11
targets:
  - {name: floor1_d1, template: {center_px: [154.79, 1910.96], size_px: 32}, kind: dot}
  - {name: floor1_d2, template: {center_px: [314.03, 1906.19], size_px: 32}, kind: dot}
  - {name: floor1_d3, template: {center_px: [477.90, 1904.72], size_px: 32}, kind: dot}
  - {name: floor1_d4, template: {center_px: [638.78, 1905.16], size_px: 32}, kind: dot}
  - {name: floor1_d5, template: {center_px: [800.68, 1905.72], size_px: 32}, kind: dot}
  - {name: floor1_d6, template: {center_px: [962.82, 1905.18], size_px: 32}, kind: dot}
  - {name: floor1_d7, template: {center_px: [1132.14, 1909.43], size_px: 32}, kind: dot}
  - {name: floor2_d1, template: {center_px: [150.69, 1419.85], size_px: 32}, kind: dot}
  - {name: floor2_d2, template: {center_px: [314.80, 1419.91], size_px: 32}, kind: dot}
  - {name: floor2_d3, template: {center_px: [476.27, 1416.94], size_px: 32}, kind: dot}
  - {name: floor2_d4, template: {center_px: [634.55, 1415.77], size_px: 32}, kind: dot}
  - {name: floor2_d5, template: {center_px: [796.23, 1417.67], size_px: 32}, kind: dot}
  - {name: floor2_d6, template: {center_px: [958.39, 1415.93], size_px: 32}, kind: dot}
  - {name: floor2_d7, template: {center_px: [1121.72, 1414.34], size_px: 32}, kind: dot}
  - {name: floor3_d1, template: {center_px: [146.87, 935.80], size_px: 32}, kind: dot}
  - {name: floor3_d2, template: {center_px: [309.23, 935.06], size_px: 32}, kind: dot}
  - {name: floor3_d3, template: {center_px: [478.09, 932.87], size_px: 32}, kind: dot}
  - {name: floor3_d4, template: {center_px: [628.57, 931.57], size_px: 32}, kind: dot}
  - {name: floor3_d5, template: {center_px: [790.20, 928.40], size_px: 32}, kind: dot}
  - {name: floor3_d6, template: {center_px: [952.44, 929.42], size_px: 32}, kind: dot}
  - {name: floor3_d7, template: {center_px: [1113.93, 929.24], size_px: 32}, kind: dot}
  - {name: floor4_d1, template: {center_px: [148.40, 466.23], size_px: 32}, kind: dot}
  - {name: floor4_d2, template: {center_px: [304.46, 463.59], size_px: 32}, kind: dot}
  - {name: floor4_d3, template: {center_px: [464.66, 457.53], size_px: 32}, kind: dot}
  - {name: floor4_d4, template: {center_px: [624.18, 456.04], size_px: 32}, kind: dot}
  - {name: floor4_d5, template: {center_px: [778.99, 453.45], size_px: 32}, kind: dot}
  - {name: floor4_d6, template: {center_px: [937.90, 451.42], size_px: 32}, kind: dot}
  - {name: floor4_d7, template: {center_px: [1103.64, 449.25], size_px: 32}, kind: dot}
scale_mm_per_px: 1.0
