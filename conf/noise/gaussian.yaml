# Sec. IV-A: zero-mean Gaussian noise on the observations y and costs j (not on u), with a
# variance proportional to the scale of the data; level is that proportion (0 = clean data).
level: 0.0
