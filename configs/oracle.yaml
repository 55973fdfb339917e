# Upper bound: perfect perception (both backends "oracle") and a judge step that is always right.
defaults: [default.yaml]
perception:
  oracle: true
reasoning:
  judge_accuracy: 1.0
