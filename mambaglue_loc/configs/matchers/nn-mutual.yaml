# Mutual nearest neighbours of the descriptors, no ratio test.
output: matches-nn-mutual
model:
  name: nearest_neighbor
  mutual_check: true
  ratio_threshold: null
  distance_threshold: null
