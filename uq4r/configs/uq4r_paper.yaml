# The paper's model: DA3-Giant backbone, width-256 decoder, 4 cross-attention blocks.
_base_: base
