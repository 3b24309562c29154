"""Names, orders and per-class facts shared by every module: classes, cameras, attributes,
modalities, the model range, the submission limit (docs/design.md, sections 2 and 3)."""

# The 10 nuScenes detection classes, official order (label i <-> CLASSES[i]).
CLASSES = (
    "car",
    "truck",
    "bus",
    "trailer",
    "construction_vehicle",
    "pedestrian",
    "motorcycle",
    "bicycle",
    "traffic_cone",
    "barrier",
)
NUM_CLASSES = len(CLASSES)
CLASS_INDEX = {name: i for i, name in enumerate(CLASSES)}  # name -> label

# Typical nuScenes box size (w, l, h) per class in metres (approximate class means).
CLASS_MEAN_SIZE = {
    "car": (1.95, 4.62, 1.73),
    "truck": (2.51, 6.93, 2.84),
    "bus": (2.94, 10.50, 3.47),
    "trailer": (2.90, 12.29, 3.87),
    "construction_vehicle": (2.73, 6.37, 3.19),
    "pedestrian": (0.67, 0.73, 1.77),
    "motorcycle": (0.77, 2.11, 1.47),
    "bicycle": (0.60, 1.70, 1.28),
    "traffic_cone": (0.41, 0.41, 1.07),
    "barrier": (2.49, 0.48, 0.98),
}

# The metric keeps a box only if its x-y ego distance is below its class's range (metres).
CLASS_RANGE = {
    "car": 50,
    "truck": 50,
    "bus": 50,
    "trailer": 50,
    "construction_vehicle": 50,
    "pedestrian": 40,
    "motorcycle": 40,
    "bicycle": 40,
    "traffic_cone": 30,
    "barrier": 30,
}

# A submission holds at most this many boxes per sample (checked on load, before filtering).
MAX_BOXES_PER_SAMPLE = 500

# The 6 cameras in the order of every [6, ...] tensor (images, lidar2img).
CAMERAS = (
    "CAM_FRONT",
    "CAM_FRONT_RIGHT",
    "CAM_FRONT_LEFT",
    "CAM_BACK",
    "CAM_BACK_LEFT",
    "CAM_BACK_RIGHT",
)
LIDAR = "LIDAR_TOP"

# Model modality -> (camera branch, LiDAR branch) present.
MODALITY_BRANCHES = {"fusion": (True, True), "camera": (True, False), "lidar": (False, True)}
MODALITIES = tuple(MODALITY_BRANCHES)

# The 8 nuScenes attributes.
ATTRIBUTES = (
    "vehicle.moving",
    "vehicle.parked",
    "vehicle.stopped",
    "pedestrian.moving",
    "pedestrian.standing",
    "pedestrian.sitting_lying_down",
    "cycle.with_rider",
    "cycle.without_rider",
)

# Model range in the LIDAR_TOP frame: x_min, y_min, z_min, x_max, y_max, z_max (metres).
# Corner signs of a unit box in the devkit's Box.corners() order, (along l, along w, along h):
# corners 0-3 are the front face (toward the heading), 4-7 the back.
BOX_CORNER_SIGNS = (
    (1, 1, 1), (1, -1, 1), (1, -1, -1), (1, 1, -1),
    (-1, 1, 1), (-1, -1, 1), (-1, -1, -1), (-1, 1, -1),
)  # fmt: skip

PC_RANGE = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)
# Decoded boxes whose center lies outside this range are discarded (reference config).
POST_CENTER_RANGE = (-61.2, -61.2, -10.0, 61.2, 61.2, 10.0)

# nuScenes category -> detection class (all other categories are ignored by detection).
CATEGORY_TO_CLASS = {
    "vehicle.car": "car",
    "vehicle.truck": "truck",
    "vehicle.bus.bendy": "bus",
    "vehicle.bus.rigid": "bus",
    "vehicle.trailer": "trailer",
    "vehicle.construction": "construction_vehicle",
    "human.pedestrian.adult": "pedestrian",
    "human.pedestrian.child": "pedestrian",
    "human.pedestrian.construction_worker": "pedestrian",
    "human.pedestrian.police_officer": "pedestrian",
    "vehicle.motorcycle": "motorcycle",
    "vehicle.bicycle": "bicycle",
    "movable_object.trafficcone": "traffic_cone",
    "movable_object.barrier": "barrier",
}
