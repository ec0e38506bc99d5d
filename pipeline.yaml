# The whole method, stage by stage (docs/runner.md describes this format).
#
#   python -m runner run pipeline.yaml --input SEQ_DIR [--input SEQ_DIR ...] --out OUT_DIR
#
# With no --input, the sequences below run: the embedded synthetic demo (a clothed subject
# "demo": a motion sequence and its turntable sequence, generated deterministically).
# Every name on the right of an input is `stage.port` (or `stage.port@prev` / `@next`: the previous / next
# frame's value); `source.port` is the sequence itself (ingest or the generator).

source:
  stage: ingest          # an --input directory or .mcap recording
  input: source
  frames: depth          # one frame step per element of this fanout output

sequences:               # default sequences when no --input is given
  - name: demo_motion
    generator: synth
    inputs: {model: body_model.model}
    params: {motion: demo, n_frames: 60, seed: 0, subject: demo, garment: shirt_trousers}
  - name: demo_turntable
    generator: synth
    inputs: {model: body_model.model}
    params: {motion: turntable, n_frames: 36, seed: 1, subject: demo, kind: turntable, garment: shirt_trousers}

stages:
  body_model: {}         # the free default body model (MakeHuman CC0 body, SMPL layout)

  triangulate:           # depth -> point-cloud mesh, segmentation leftovers dropped (+ ~2k-vertex subsample)
    inputs: {depth: source.depth, meta: source.meta}
  sihks:                 # scale-invariant heat kernel signatures of the subsample
    inputs: {mesh: triangulate.mesh_sub}
  rig:                   # the body model's NRICP sub-body and IK markers, made once for the chain's steps
    params_from: track
    inputs: {model: body_model.model}
  align:                 # NRICP of M_t-1 onto M_t with SIHKS landmarks
    inputs:
      mesh: triangulate.mesh
      mesh_sub: triangulate.mesh_sub
      sihks: sihks.sihks
      mesh_sub_prev: triangulate.mesh_sub@prev
      sihks_prev: sihks.sihks@prev
  track:                 # coarse IK, fine NRICP, IK, refinement: one step per frame, chained
    inputs:
      model: body_model.model
      markers: source.markers
      cloud: triangulate.mesh_sub
      cloud_prev: triangulate.mesh_sub@prev
      aligned: align.aligned
      state_prev: track.state@prev
      depth: triangulate.depth   # the segmented depth image, leftovers dropped: the free-space term
      meta: source.meta
      # an automatic first frame is judged by the 5 frames after it (track.init_lookahead_frames):
      # at the first frame, the first 6 frames' values; None at the others
      mesh_head: triangulate.mesh@head:1
      cloud_head: triangulate.mesh_sub@head:6
      aligned_head: align.aligned@head:6
      depth_head: triangulate.depth@head:6
      rig: rig.rig
  track_back:            # the chain again, backward in time, in journeys of 60 frames (track_back.window_frames;
    params_from: track   # 0: one), each from track's fit at its tile's last frame (tiled=false: the first alone;
    inputs:              # it reads its own @next, so it runs last frame to first), with track's parameters
                         # (--set track.x reaches it); enabled=false: forward only
      model: body_model.model
      cloud: triangulate.mesh_sub
      cloud_next: triangulate.mesh_sub@next
      aligned_next: align.aligned@next   # the forward alignment into the next frame, turned round
      state_next: track_back.state@next
      forward: track.state
      depth: triangulate.depth
      meta: source.meta
      rig: rig.rig
  track_again:           # the chain forward again, from track_back's fit of the first frame (the automatic
    params_from: track   # start's errors are not carried on) over its first journey; --set
    inputs:              # track_again.enabled=false: two passes
      model: body_model.model
      cloud: triangulate.mesh_sub
      cloud_prev: triangulate.mesh_sub@prev
      aligned: align.aligned
      state_prev: track_again.state@prev
      backward: track_back.state
      backward_prev: track_back.state@prev   # where the first journey ends
      depth: triangulate.depth
      meta: source.meta
      rig: rig.rig
  smooth:                # track_back fused with track_again (or with track when it is off) over the first
    inputs:              # window, with track after it, then zero-phase smoothing over time
      state: track.state
      backward: track_back.state
      again: track_again.state
      model: body_model.model
      depth: triangulate.depth   # the free-space gate: where the passes' mean lies in seen empty space
      meta: source.meta

  retrieve:              # consensus mesh, one per subject: front/back canonical frames
    group_by: source.meta.subject
    members: succeeded   # a sequence of the subject that fails is left out (a warning), not the subject's mesh
    inputs: {state: smooth.state, meta: source.meta}
  fusion:
    group_by: source.meta.subject
    members: succeeded
    inputs:
      cloud: triangulate.mesh
      state: smooth.state
      meta: source.meta
      model: body_model.model
      canon: retrieve.canon
      selection: retrieve.selection
  poisson:
    group_by: source.meta.subject
    inputs: {front: fusion.front, back: fusion.back, model: body_model.model, canon: retrieve.canon}
  arap:                  # the consensus mesh reposed to every frame
    inputs: {cmesh: poisson.cmesh, canon: retrieve.canon, state: smooth.state, model: body_model.model}
  surface:               # ... and moved along its normals onto each frame's depth (smoothed over time)
    inputs: {cmesh_posed: arap.cmesh_posed, cloud: triangulate.mesh_sub}

  evaluate:
    inputs:
      body: smooth.body
      cmesh_posed: surface.cmesh_posed
      gt: source.gt
      state: smooth.state
      cloud: triangulate.mesh
      model: body_model.model
      depth: triangulate.depth   # where the camera saw empty space: fit.json's free_space_share
      meta: source.meta
  export_params:
    inputs: {state: smooth.state, meta: source.meta, model: body_model.model}
  track_mcap:
    inputs:
      cloud: triangulate.mesh   # the input point cloud at full resolution (outputs.md), not the ~2k subsample
      body: smooth.body
      cmesh_posed: surface.cmesh_posed
      state: smooth.state
      meta: source.meta
      model: body_model.model
  render:                # key frames; the meshes' vertices in seen free space drawn red (evaluate's free_space_share)
    inputs: {cloud: triangulate.mesh, body: smooth.body, cmesh_posed: surface.cmesh_posed, meta: source.meta,
             depth: triangulate.depth}

exports:
  "{sequence}/params.npz": export_params.params
  "{sequence}/body/{frame:06d}.ply": smooth.body
  "{sequence}/cmesh_posed/{frame:06d}.ply": surface.cmesh_posed
  "{sequence}/metrics.json": evaluate.metrics
  "{sequence}/parts.json": evaluate.parts   # where the tracked body is off, per body part (beyond outputs.md)
  "{sequence}/fit.json": evaluate.fit       # the figures that need no gt/: residuals, free-space share
  "{sequence}/track.mcap": track_mcap.mcap
  "{sequence}/render.png": render.sheet
  "{sequence}/cmesh.ply": poisson.cmesh   # the subject's consensus mesh, in each of its sequences
