# Nominal eye-to-hand mount: camera 0.6 m above the belt, looking straight down, image x along the belt.
# `python -m calib handeye` replaces it with a measured one.
parent_frame: base
child_frame: camera
translation: [0.0, 0.32, 0.8]
rotation: [1.0, 0.0, 0.0, 0.0]
