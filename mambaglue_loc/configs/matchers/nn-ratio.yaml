# hloc's NN-ratio: Lowe's ratio test at 0.8 on L2 distances, with the mutual check.
output: matches-nn-ratio
model:
  name: nearest_neighbor
  mutual_check: true
  ratio_threshold: 0.8
  distance_threshold: null
