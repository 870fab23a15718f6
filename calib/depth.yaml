# The LeTMC-520's depth camera (Astra Pro, 640×480 depth mode, nominal 58° horizontal field of view) and
# where it sits against the colour camera: T_colour_depth (depth-camera points → colour-camera points).
# Nominal figures; the vendor's per-unit values replace them where known.
image_width: 640
image_height: 480
camera_name: letmc520_depth
camera_matrix: {rows: 3, cols: 3, data: [577.3, 0.0, 319.5, 0.0, 577.3, 239.5, 0.0, 0.0, 1.0]}
distortion_model: plumb_bob
distortion_coefficients: {rows: 1, cols: 5, data: [0.0, 0.0, 0.0, 0.0, 0.0]}
parent_frame: colour
child_frame: depth
translation: [0.025, 0.0, 0.0]
rotation: [0.0, 0.0, 0.0, 1.0]
