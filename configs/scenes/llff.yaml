# The eight LLFF forward-facing scenes (nerf_llff_data), as in the paper's LLFF table. See docs/evaluation.md.
dataset: llff
scenes: [fern, flower, fortress, horns, leaves, orchids, room, trex]
