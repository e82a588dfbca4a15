# MPI-Sintel (training, final pass) with an SD2 DMS checkpoint fine-tuned on Sintel
# (conf/generator/sd2_sintel.yaml). Paper (Sec. 4.1 and the supplementary's sampling cost):
# DDPM, 50 steps; 6.04 s per view at 436x1024 on one A6000.
_base_: default.yaml
input: /data/sintel
dataset: sintel
output: /data/views/sintel
model: /data/models/dms-sd2-sintel
# the authors' Sintel middle view: the right image "to left" at X = 2 (their
# evaluations/mpi_evaluations/net_new_view_med.py), s = 0.5, stored as rl_x2
views: [ll, rr, r-x2]
# the authors' inference conventions (dms_ray/generator/conventions.py): frames
# zero-padded at the bottom / right to their fixed size, Sintel 436x1024 -> 440x1024
conventions: auto     # the model's recorded ones, else the authors' (SD2 + --unet)
pad_to: [440, 1024]
steps: 50
scheduler: ddpm
batch_size: 2
unet_batch: 6
