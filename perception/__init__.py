"""The torch perception front-end of MVP-Nav (the paper's Physical Perception section).

Modules, in the order a stage flows through them (``pipeline.stage_update`` runs them together):

- ``types``: the contracts: ``StageFrames`` (images, odometry, camera height),
  ``GeometryPrediction`` (a geometry model's depth and cameras in its own frame) and
  ``Detections`` (instance masks in the target, object and floor groups).
- ``backends``: what produces those: the simulated foundation model (the default in simulation,
  from the renderer's ground truth with configured noise) and adapters for VGGT, Depth Anything 3,
  GroundingDINO + SAM and LightGlue.
- ``stage``: the buffer of at most 30 frames per stage.
- ``alignment``: the stage's similarity to the world, by Umeyama or the camera height.
- ``backproject``, ``occupancy``: metric points and the BEV obstacle, floor and explored maps.
- ``obb``, ``instances``, ``gssl``, ``gssl_json``: upright boxes, the Global Spatial Semantic List,
  its export to ``mvpnav_jax.Entities`` (DLPack) and the JSON language backends read.

It imports torch, never the planner's JAX (only ``gssl.to_entities`` does, when called).
"""
