# SceneFlow (FlyingThings3D) stage 2 with PASMnet: 540x960 frames, batch 8, cosine lr from
# 1e-4, max disparity 192; views from jobs/generate.py with conf/generate/sceneflow.yaml.
# The first stage of the two-stage recipe: kitti_pasmnet_finetune.yaml starts from this run.
_base_: base.yaml
name: sceneflow_pasmnet
output: outputs/sceneflow_pasmnet
data:
  views: outputs/generate_sceneflow/views
  use: [r, ll, rr, c]
  crop: [256, 512]
  max_val: 40
  train_split: TRAIN      # the flyingthings3d layout's splits: --data TRAIN_SHARDS
  val_split: TEST         # --val-data TEST_SHARDS
model:
  backbone: pasmnet
  max_disp: 192
loss:
  kind: pasmnet          # PASMnet's published objective, the DMS minimum replacing its photometric term
train:
  max_steps: 100000       # the paper's SceneFlow schedule: 100 k steps
  epochs: 0
  checkpoint_every: 5000
  eval_every: 5000
