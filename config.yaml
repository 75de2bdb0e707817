# lsfcorpus configuration: the built-in demo. Copy this file, point it at your captures
# and rig, and run: snakemake --cores 2 --configfile my.yaml
# Every key, its meaning and its default: workflow/schemas/config.schema.yaml
captures: demo/captures
rig: demo/rig
rig_neutral: neutral.obj
rig_units: cm
marker_map: demo/marker_map.csv
emotions: [joy, surprise, anger, fear, sadness, disgust]
annotation_tier: emotion
seed: 2016

stabilise:
  max_gap_s: 0.1
  lowpass_hz: 0

solve:
  mode: temporal   # strengths: auto (cross-validated per actor, results/strengths/)

segment:
  n_states: 3
  n_mix: 20

train:
  n_states: 5      # the paper's size, trained as is with model_choice: {mode: fixed};
  n_mix: 20        # the default (cv) chooses states x components x covariance per model set

composite:
  prob_out: 0.01
