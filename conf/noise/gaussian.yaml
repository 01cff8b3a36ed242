# Sec. IV-A: zero-mean Gaussian noise on the observations y and costs j (not on u), with a
# variance proportional to the scale of the data; level is that proportion (0 = clean data).
level: 0.0
"on": [y, j]  # which measurements get noise: y (observations), j (cost) or both (the paper); the
             # draws do not depend on it, so noise.on=[y] is the y part of the noise on both
