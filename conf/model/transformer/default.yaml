# modules.scene_encoder.TransformerSpec: the paper's "General Transformer Parameters", every transformer of a model.
# The model configs extend it through their defaults lists (transformer: default | scene_encoder) and override only
# a key they change.
d_model: 128
num_heads: 8
dim_feedforward: 128  # not in the paper: the reading that gives Table 1's 2.5M parameters
dropout: 0.1
