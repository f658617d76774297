"""The subset of l5kit's ``road_network.proto`` that the semantic map needs, built at import time.

The descriptor is assembled with ``descriptor_pb2`` so neither protoc nor generated code is needed. Only the
field numbers and wire types define the binary format, so a subset with the official numbers reads and writes
the real ``semantic_map.pb`` (fields not declared here are kept as unknown fields when parsing). Package and
message nesting follow l5kit except the package name (``l5kit.maps``; the binary does not contain it).
"""

from __future__ import annotations

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

_PACKAGE = "l5kit.maps"
_F = descriptor_pb2.FieldDescriptorProto
_REPEATED = _F.LABEL_REPEATED


def _field(name: str, number: int, kind: int, type_name: str | None = None, *, repeated: bool = False,
           oneof: int | None = None) -> descriptor_pb2.FieldDescriptorProto:
    """One field; ``type_name`` is relative to the package (e.g. "Lane.Boundary")."""
    field = _F(name=name, number=number, type=kind, label=_REPEATED if repeated else _F.LABEL_OPTIONAL)
    if type_name is not None:
        field.type_name = f".{_PACKAGE}.{type_name}"
    if oneof is not None:
        field.oneof_index = oneof
    return field


def _message(name: str, fields: list[descriptor_pb2.FieldDescriptorProto], *,
             nested: tuple[descriptor_pb2.DescriptorProto, ...] = (),
             enums: tuple[descriptor_pb2.EnumDescriptorProto, ...] = (),
             oneofs: tuple[str, ...] = ()) -> descriptor_pb2.DescriptorProto:
    message = descriptor_pb2.DescriptorProto(name=name, field=fields, nested_type=list(nested),
                                             enum_type=list(enums))
    message.oneof_decl.extend(descriptor_pb2.OneofDescriptorProto(name=o) for o in oneofs)
    return message


def _enum(name: str, values: list[str]) -> descriptor_pb2.EnumDescriptorProto:
    return descriptor_pb2.EnumDescriptorProto(name=name, value=[
        descriptor_pb2.EnumValueDescriptorProto(name=v, number=i) for i, v in enumerate(values)])


def _msg(name: str, number: int, type_name: str, **kw) -> descriptor_pb2.FieldDescriptorProto:
    return _field(name, number, _F.TYPE_MESSAGE, type_name, **kw)


def _deltas(prefix: str, suffix: str, first_number: int) -> list[descriptor_pb2.FieldDescriptorProto]:
    """The x, y, z repeated sint32 cm deltas shared by lane boundaries and traffic control elements."""
    return [_field(f"{prefix}{axis}{suffix}", first_number + i, _F.TYPE_SINT32, repeated=True)
            for i, axis in enumerate("xyz")]


def _file() -> descriptor_pb2.FileDescriptorProto:
    boundary = _message("Boundary", _deltas("vertex_deltas_", "_cm", 1))
    turn_type = _enum("TurnType",
                      ["UNKNOWN", "THROUGH", "LEFT", "SHARP_LEFT", "RIGHT", "SHARP_RIGHT", "U_TURN"])
    lane = _message("Lane", [
        _msg("geo_frame", 2, "GeoFrame"),
        _msg("left_boundary", 3, "Lane.Boundary"),
        _msg("right_boundary", 4, "Lane.Boundary"),
        _msg("lanes_ahead", 5, "GlobalId", repeated=True),
        _msg("adjacent_lane_change_left", 6, "GlobalId"),
        _msg("adjacent_lane_change_right", 7, "GlobalId"),
        _msg("traffic_controls", 8, "GlobalId", repeated=True),
        _field("can_have_parked_cars", 10, _F.TYPE_BOOL),
        _field("turn_type_in_parent_junction", 13, _F.TYPE_ENUM, "Lane.TurnType"),
    ], nested=(boundary,), enums=(turn_type,))

    tce = "TrafficControlElement"
    face_kinds = [("signal_red_face", 11), ("signal_yellow_face", 12), ("signal_green_face", 13)]
    traffic_control = _message(tce, [
        _msg("geo_frame", 2, "GeoFrame"),
        *_deltas("points_", "_deltas_cm", 3),
        _field("geometry_type", 48, _F.TYPE_ENUM, f"{tce}.GeometryType"),
        *[_msg(name, number, f"{tce}.TrafficLightFaceState", oneof=0) for name, number in face_kinds],
        _msg("pedestrian_crosswalk", 16, f"{tce}.PedestrianCrosswalk", oneof=0),
        _msg("traffic_light", 29, f"{tce}.TrafficLight", oneof=0),
    ], nested=(
        _message("PedestrianCrosswalk", [_msg("traffic_lights", 1, "GlobalId", repeated=True)]),
        _message("TrafficLightFaceState", []),
        _message("TrafficLight", [_msg("face_states", 3, "GlobalId", repeated=True)]),
    ), enums=(_enum("GeometryType", ["UKNOWN", "POINT", "MULTI_POINT", "LINESTRING", "POLYGON"]),),
        oneofs=("Type",))

    element = _message("Element", [
        _msg("lane", 3, "Lane", oneof=0),
        _msg("traffic_control_element", 4, tce, oneof=0),
    ], oneofs=("element",))

    messages = [
        _message("GlobalId", [_field("id", 1, _F.TYPE_BYTES)]),
        _message("GeoLocation", [
            _field("lat_e7", 1, _F.TYPE_SFIXED32),
            _field("lng_e7", 2, _F.TYPE_SFIXED32),
            _field("altitude_cm", 3, _F.TYPE_SINT32, oneof=0),
        ], oneofs=("Altitude",)),
        _message("GeoFrame", [_msg("origin", 1, "GeoLocation"), _field("bearing_degrees", 2, _F.TYPE_FLOAT)]),
        _message("LatLngBox", [_msg("south_west", 1, "GeoLocation"), _msg("north_east", 2, "GeoLocation")]),
        lane,
        traffic_control,
        _message("MapElement", [
            _msg("id", 1, "GlobalId"),
            _msg("element", 2, "MapElement.Element"),
            _msg("bounding_box", 3, "LatLngBox"),
        ], nested=(element,)),
        _message("MapFragment", [
            _field("name", 1, _F.TYPE_STRING),
            _msg("elements", 2, "MapElement", repeated=True),
        ]),
    ]
    return descriptor_pb2.FileDescriptorProto(name="l5kit/maps/road_network.proto", package=_PACKAGE,
                                              syntax="proto3", message_type=messages)


_POOL = descriptor_pool.DescriptorPool()
_POOL.Add(_file())


def _cls(name: str):
    return message_factory.GetMessageClass(_POOL.FindMessageTypeByName(f"{_PACKAGE}.{name}"))


GlobalId = _cls("GlobalId")
GeoLocation = _cls("GeoLocation")
GeoFrame = _cls("GeoFrame")
LatLngBox = _cls("LatLngBox")
Lane = _cls("Lane")
TrafficControlElement = _cls("TrafficControlElement")
MapElement = _cls("MapElement")
MapFragment = _cls("MapFragment")
