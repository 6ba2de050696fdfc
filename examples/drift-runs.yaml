# The 20-run drift of the operation demo (kfalign.demo_operation; kfalign simulate --runs):
# the VELO's right half is stable in runs 1-6, moves 2 um per run in x in runs 7-12, and
# steps 5 um in y at run 16 (mm).
runs: 20
drift: {from: 7, to: 12, halves: {alignables: Right, T: [0.002, 0.0, 0.0]}}
steps:
  16: {halves: {alignables: Right, T: [0.0, 0.005, 0.0]}}
