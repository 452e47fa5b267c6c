"""Our own protobuf schema for the WOMD ``Scenario`` message, built in Python at import time.

Written from the field tables of metrics-and-formats-notes WOMD format §3 (field numbers and types are interface
facts); no ``.proto`` file is copied and no ``protoc`` step is needed: the descriptors are assembled
as a ``FileDescriptorProto`` and turned into message classes with ``message_factory``. Only the
fields this project reads are declared; the parser skips the rest (LiDAR / camera fields 12, 13).

Enums are declared as ``int32``: the wire encoding (varint) is the same, and an ``int32`` keeps
values that a newer dataset release may add instead of moving them to unknown fields.

Usage::

    from data_prep.readers.womd_proto import Scenario
    msg = Scenario.FromString(payload)
"""

from __future__ import annotations

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

_PACKAGE = "epd_womd"  # our own package name: never clashes with an installed waymo_open_dataset

_F = descriptor_pb2.FieldDescriptorProto
_SCALAR = {
    "double": _F.TYPE_DOUBLE,
    "float": _F.TYPE_FLOAT,
    "int64": _F.TYPE_INT64,
    "int32": _F.TYPE_INT32,
    "bool": _F.TYPE_BOOL,
    "string": _F.TYPE_STRING,
}

# message name -> [(field name, number, type, repeated, oneof name or None)]; a type that is not a
# scalar name is a message of this file.
_MESSAGES: dict[str, list[tuple[str, int, str, bool, str | None]]] = {
    "ObjectState": [
        ("center_x", 2, "double", False, None),
        ("center_y", 3, "double", False, None),
        ("center_z", 4, "double", False, None),
        ("length", 5, "float", False, None),
        ("width", 6, "float", False, None),
        ("height", 7, "float", False, None),
        ("heading", 8, "float", False, None),
        ("velocity_x", 9, "float", False, None),
        ("velocity_y", 10, "float", False, None),
        ("valid", 11, "bool", False, None),
    ],
    "Track": [
        ("id", 1, "int32", False, None),
        # enum 0 UNSET 1 VEHICLE 2 PEDESTRIAN 3 CYCLIST 4 OTHER
        ("object_type", 2, "int32", False, None),
        ("states", 3, "ObjectState", True, None),
    ],
    "RequiredPrediction": [
        ("track_index", 1, "int32", False, None),
        ("difficulty", 2, "int32", False, None),  # enum 0 NONE 1 LEVEL_1 2 LEVEL_2
    ],
    "MapPoint": [
        ("x", 1, "double", False, None),
        ("y", 2, "double", False, None),
        ("z", 3, "double", False, None),
    ],
    "TrafficSignalLaneState": [
        ("lane", 1, "int64", False, None),
        ("state", 2, "int32", False, None),  # enum 0 UNKNOWN .. 8 FLASHING_CAUTION
        ("stop_point", 3, "MapPoint", False, None),
    ],
    "DynamicMapState": [
        ("lane_states", 1, "TrafficSignalLaneState", True, None),
    ],
    "BoundarySegment": [
        ("lane_start_index", 1, "int32", False, None),
        ("lane_end_index", 2, "int32", False, None),
        ("boundary_feature_id", 3, "int64", False, None),
        ("boundary_type", 4, "int32", False, None),
    ],
    "LaneNeighbor": [
        ("feature_id", 1, "int64", False, None),
        ("self_start_index", 2, "int32", False, None),
        ("self_end_index", 3, "int32", False, None),
        ("neighbor_start_index", 4, "int32", False, None),
        ("neighbor_end_index", 5, "int32", False, None),
        ("boundaries", 6, "BoundarySegment", True, None),
    ],
    "LaneCenter": [
        ("speed_limit_mph", 1, "double", False, None),
        # enum 0 UNDEFINED 1 FREEWAY 2 SURFACE_STREET 3 BIKE_LANE
        ("type", 2, "int32", False, None),
        ("interpolating", 3, "bool", False, None),
        ("polyline", 8, "MapPoint", True, None),
        ("entry_lanes", 9, "int64", True, None),
        ("exit_lanes", 10, "int64", True, None),
        ("left_neighbors", 11, "LaneNeighbor", True, None),
        ("right_neighbors", 12, "LaneNeighbor", True, None),
        ("left_boundaries", 13, "BoundarySegment", True, None),
        ("right_boundaries", 14, "BoundarySegment", True, None),
    ],
    "RoadLine": [
        ("type", 1, "int32", False, None),
        ("polyline", 2, "MapPoint", True, None),
    ],
    "RoadEdge": [
        ("type", 1, "int32", False, None),
        ("polyline", 2, "MapPoint", True, None),
    ],
    "StopSign": [
        ("lane", 1, "int64", True, None),
        ("position", 2, "MapPoint", False, None),
    ],
    "Crosswalk": [("polygon", 1, "MapPoint", True, None)],
    "SpeedBump": [("polygon", 1, "MapPoint", True, None)],
    "Driveway": [("polygon", 1, "MapPoint", True, None)],
    "MapFeature": [
        ("id", 1, "int64", False, None),
        ("lane", 3, "LaneCenter", False, "feature_data"),
        ("road_line", 4, "RoadLine", False, "feature_data"),
        ("road_edge", 5, "RoadEdge", False, "feature_data"),
        ("stop_sign", 7, "StopSign", False, "feature_data"),
        ("crosswalk", 8, "Crosswalk", False, "feature_data"),
        ("speed_bump", 9, "SpeedBump", False, "feature_data"),
        ("driveway", 10, "Driveway", False, "feature_data"),
    ],
    "Scenario": [
        ("scenario_id", 5, "string", False, None),
        ("timestamps_seconds", 1, "double", True, None),
        ("current_time_index", 10, "int32", False, None),
        ("tracks", 2, "Track", True, None),
        ("dynamic_map_states", 7, "DynamicMapState", True, None),
        ("map_features", 8, "MapFeature", True, None),
        ("sdc_track_index", 6, "int32", False, None),
        ("objects_of_interest", 4, "int32", True, None),
        ("tracks_to_predict", 11, "RequiredPrediction", True, None),
    ],
    # The same wire message read for its id only (indexing pass over many files): every other
    # field is skipped by the parser.
    "ScenarioHeader": [
        ("scenario_id", 5, "string", False, None),
    ],
}


def _file_descriptor() -> descriptor_pb2.FileDescriptorProto:
    """The proto2 ``FileDescriptorProto`` holding every message of ``_MESSAGES``."""
    fdp = descriptor_pb2.FileDescriptorProto(
        name="epd_womd_scenario.proto", package=_PACKAGE, syntax="proto2"
    )
    for msg_name, fields in _MESSAGES.items():
        mdp = fdp.message_type.add(name=msg_name)
        oneofs: list[str] = []
        for name, number, typ, repeated, oneof in fields:
            fd = mdp.field.add(
                name=name, number=number, label=_F.LABEL_REPEATED if repeated else _F.LABEL_OPTIONAL
            )
            if typ in _SCALAR:
                fd.type = _SCALAR[typ]
            else:
                fd.type = _F.TYPE_MESSAGE
                fd.type_name = f".{_PACKAGE}.{typ}"
            if oneof is not None:
                if oneof not in oneofs:
                    oneofs.append(oneof)
                    mdp.oneof_decl.add(name=oneof)
                fd.oneof_index = oneofs.index(oneof)
    return fdp


_POOL = descriptor_pool.DescriptorPool()
_POOL.Add(_file_descriptor())


def message_class(name: str):
    """The generated message class ``name`` (e.g. ``"Scenario"``, ``"MapFeature"``)."""
    desc = _POOL.FindMessageTypeByName(f"{_PACKAGE}.{name}")
    if hasattr(message_factory, "GetMessageClass"):  # protobuf >= 4.22
        return message_factory.GetMessageClass(desc)
    return message_factory.MessageFactory(_POOL).GetPrototype(desc)  # older 4.x releases


Scenario = message_class("Scenario")
MapFeature = message_class("MapFeature")
Track = message_class("Track")
ObjectState = message_class("ObjectState")
ScenarioHeader = message_class("ScenarioHeader")
