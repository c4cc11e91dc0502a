from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class MapFormat(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    MAP_FORMAT_UNSPECIFIED: _ClassVar[MapFormat]
    MAP_FORMAT_PLY: _ClassVar[MapFormat]
    MAP_FORMAT_COLMAP_TAR: _ClassVar[MapFormat]
    MAP_FORMAT_PACKED: _ClassVar[MapFormat]
MAP_FORMAT_UNSPECIFIED: MapFormat
MAP_FORMAT_PLY: MapFormat
MAP_FORMAT_COLMAP_TAR: MapFormat
MAP_FORMAT_PACKED: MapFormat

class PackedCloud(_message.Message):
    __slots__ = ("num_points", "points", "viewpoints", "normals")
    NUM_POINTS_FIELD_NUMBER: _ClassVar[int]
    POINTS_FIELD_NUMBER: _ClassVar[int]
    VIEWPOINTS_FIELD_NUMBER: _ClassVar[int]
    NORMALS_FIELD_NUMBER: _ClassVar[int]
    num_points: int
    points: bytes
    viewpoints: bytes
    normals: bytes
    def __init__(self, num_points: _Optional[int] = ..., points: _Optional[bytes] = ..., viewpoints: _Optional[bytes] = ..., normals: _Optional[bytes] = ...) -> None: ...

class UploadOptions(_message.Message):
    __slots__ = ("auto_merge",)
    AUTO_MERGE_FIELD_NUMBER: _ClassVar[int]
    auto_merge: bool
    def __init__(self, auto_merge: _Optional[bool] = ...) -> None: ...

class UploadHeader(_message.Message):
    __slots__ = ("name", "format", "options", "labels", "geo", "device_frame")
    class LabelsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: str
        def __init__(self, key: _Optional[str] = ..., value: _Optional[str] = ...) -> None: ...
    NAME_FIELD_NUMBER: _ClassVar[int]
    FORMAT_FIELD_NUMBER: _ClassVar[int]
    OPTIONS_FIELD_NUMBER: _ClassVar[int]
    LABELS_FIELD_NUMBER: _ClassVar[int]
    GEO_FIELD_NUMBER: _ClassVar[int]
    DEVICE_FRAME_FIELD_NUMBER: _ClassVar[int]
    name: str
    format: MapFormat
    options: UploadOptions
    labels: _containers.ScalarMap[str, str]
    geo: GeoHint
    device_frame: DeviceFrame
    def __init__(self, name: _Optional[str] = ..., format: _Optional[_Union[MapFormat, str]] = ..., options: _Optional[_Union[UploadOptions, _Mapping]] = ..., labels: _Optional[_Mapping[str, str]] = ..., geo: _Optional[_Union[GeoHint, _Mapping]] = ..., device_frame: _Optional[_Union[DeviceFrame, _Mapping]] = ...) -> None: ...

class DeviceFrame(_message.Message):
    __slots__ = ("up", "metric", "up_accuracy_deg", "scale_accuracy")
    UP_FIELD_NUMBER: _ClassVar[int]
    METRIC_FIELD_NUMBER: _ClassVar[int]
    UP_ACCURACY_DEG_FIELD_NUMBER: _ClassVar[int]
    SCALE_ACCURACY_FIELD_NUMBER: _ClassVar[int]
    up: Vec3
    metric: bool
    up_accuracy_deg: float
    scale_accuracy: float
    def __init__(self, up: _Optional[_Union[Vec3, _Mapping]] = ..., metric: _Optional[bool] = ..., up_accuracy_deg: _Optional[float] = ..., scale_accuracy: _Optional[float] = ...) -> None: ...

class GeoHint(_message.Message):
    __slots__ = ("latitude_deg", "longitude_deg", "height_m", "accuracy_m")
    LATITUDE_DEG_FIELD_NUMBER: _ClassVar[int]
    LONGITUDE_DEG_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_M_FIELD_NUMBER: _ClassVar[int]
    ACCURACY_M_FIELD_NUMBER: _ClassVar[int]
    latitude_deg: float
    longitude_deg: float
    height_m: float
    accuracy_m: float
    def __init__(self, latitude_deg: _Optional[float] = ..., longitude_deg: _Optional[float] = ..., height_m: _Optional[float] = ..., accuracy_m: _Optional[float] = ...) -> None: ...

class UploadMapRequest(_message.Message):
    __slots__ = ("header", "chunk")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    CHUNK_FIELD_NUMBER: _ClassVar[int]
    header: UploadHeader
    chunk: bytes
    def __init__(self, header: _Optional[_Union[UploadHeader, _Mapping]] = ..., chunk: _Optional[bytes] = ...) -> None: ...

class Map(_message.Message):
    __slots__ = ("id", "name", "format", "num_points", "num_viewpoints", "has_normals", "created_at_ms", "stored_bytes", "merge_job_ids", "labels", "geo", "device_frame")
    class LabelsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: str
        def __init__(self, key: _Optional[str] = ..., value: _Optional[str] = ...) -> None: ...
    ID_FIELD_NUMBER: _ClassVar[int]
    NAME_FIELD_NUMBER: _ClassVar[int]
    FORMAT_FIELD_NUMBER: _ClassVar[int]
    NUM_POINTS_FIELD_NUMBER: _ClassVar[int]
    NUM_VIEWPOINTS_FIELD_NUMBER: _ClassVar[int]
    HAS_NORMALS_FIELD_NUMBER: _ClassVar[int]
    CREATED_AT_MS_FIELD_NUMBER: _ClassVar[int]
    STORED_BYTES_FIELD_NUMBER: _ClassVar[int]
    MERGE_JOB_IDS_FIELD_NUMBER: _ClassVar[int]
    LABELS_FIELD_NUMBER: _ClassVar[int]
    GEO_FIELD_NUMBER: _ClassVar[int]
    DEVICE_FRAME_FIELD_NUMBER: _ClassVar[int]
    id: str
    name: str
    format: str
    num_points: int
    num_viewpoints: int
    has_normals: bool
    created_at_ms: int
    stored_bytes: int
    merge_job_ids: _containers.RepeatedScalarFieldContainer[str]
    labels: _containers.ScalarMap[str, str]
    geo: GeoHint
    device_frame: DeviceFrame
    def __init__(self, id: _Optional[str] = ..., name: _Optional[str] = ..., format: _Optional[str] = ..., num_points: _Optional[int] = ..., num_viewpoints: _Optional[int] = ..., has_normals: _Optional[bool] = ..., created_at_ms: _Optional[int] = ..., stored_bytes: _Optional[int] = ..., merge_job_ids: _Optional[_Iterable[str]] = ..., labels: _Optional[_Mapping[str, str]] = ..., geo: _Optional[_Union[GeoHint, _Mapping]] = ..., device_frame: _Optional[_Union[DeviceFrame, _Mapping]] = ...) -> None: ...

class Labels(_message.Message):
    __slots__ = ("values",)
    class ValuesEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: str
        def __init__(self, key: _Optional[str] = ..., value: _Optional[str] = ...) -> None: ...
    VALUES_FIELD_NUMBER: _ClassVar[int]
    values: _containers.ScalarMap[str, str]
    def __init__(self, values: _Optional[_Mapping[str, str]] = ...) -> None: ...

class UpdateMapRequest(_message.Message):
    __slots__ = ("id", "name", "labels", "device_frame", "clear_device_frame")
    ID_FIELD_NUMBER: _ClassVar[int]
    NAME_FIELD_NUMBER: _ClassVar[int]
    LABELS_FIELD_NUMBER: _ClassVar[int]
    DEVICE_FRAME_FIELD_NUMBER: _ClassVar[int]
    CLEAR_DEVICE_FRAME_FIELD_NUMBER: _ClassVar[int]
    id: str
    name: str
    labels: Labels
    device_frame: DeviceFrame
    clear_device_frame: bool
    def __init__(self, id: _Optional[str] = ..., name: _Optional[str] = ..., labels: _Optional[_Union[Labels, _Mapping]] = ..., device_frame: _Optional[_Union[DeviceFrame, _Mapping]] = ..., clear_device_frame: _Optional[bool] = ...) -> None: ...

class GetMapRequest(_message.Message):
    __slots__ = ("id",)
    ID_FIELD_NUMBER: _ClassVar[int]
    id: str
    def __init__(self, id: _Optional[str] = ...) -> None: ...

class ListMapsRequest(_message.Message):
    __slots__ = ("page_size", "page_token", "labels")
    class LabelsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: str
        def __init__(self, key: _Optional[str] = ..., value: _Optional[str] = ...) -> None: ...
    PAGE_SIZE_FIELD_NUMBER: _ClassVar[int]
    PAGE_TOKEN_FIELD_NUMBER: _ClassVar[int]
    LABELS_FIELD_NUMBER: _ClassVar[int]
    page_size: int
    page_token: str
    labels: _containers.ScalarMap[str, str]
    def __init__(self, page_size: _Optional[int] = ..., page_token: _Optional[str] = ..., labels: _Optional[_Mapping[str, str]] = ...) -> None: ...

class ListMapsResponse(_message.Message):
    __slots__ = ("maps", "next_page_token")
    MAPS_FIELD_NUMBER: _ClassVar[int]
    NEXT_PAGE_TOKEN_FIELD_NUMBER: _ClassVar[int]
    maps: _containers.RepeatedCompositeFieldContainer[Map]
    next_page_token: str
    def __init__(self, maps: _Optional[_Iterable[_Union[Map, _Mapping]]] = ..., next_page_token: _Optional[str] = ...) -> None: ...

class DeleteMapRequest(_message.Message):
    __slots__ = ("id",)
    ID_FIELD_NUMBER: _ClassVar[int]
    id: str
    def __init__(self, id: _Optional[str] = ...) -> None: ...

class DeleteMapResponse(_message.Message):
    __slots__ = ("deleted",)
    DELETED_FIELD_NUMBER: _ClassVar[int]
    deleted: bool
    def __init__(self, deleted: _Optional[bool] = ...) -> None: ...

class Quaternion(_message.Message):
    __slots__ = ("w", "x", "y", "z")
    W_FIELD_NUMBER: _ClassVar[int]
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    Z_FIELD_NUMBER: _ClassVar[int]
    w: float
    x: float
    y: float
    z: float
    def __init__(self, w: _Optional[float] = ..., x: _Optional[float] = ..., y: _Optional[float] = ..., z: _Optional[float] = ...) -> None: ...

class Vec3(_message.Message):
    __slots__ = ("x", "y", "z")
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    Z_FIELD_NUMBER: _ClassVar[int]
    x: float
    y: float
    z: float
    def __init__(self, x: _Optional[float] = ..., y: _Optional[float] = ..., z: _Optional[float] = ...) -> None: ...

class Sim3(_message.Message):
    __slots__ = ("scale", "rotation", "translation", "matrix")
    SCALE_FIELD_NUMBER: _ClassVar[int]
    ROTATION_FIELD_NUMBER: _ClassVar[int]
    TRANSLATION_FIELD_NUMBER: _ClassVar[int]
    MATRIX_FIELD_NUMBER: _ClassVar[int]
    scale: float
    rotation: Quaternion
    translation: Vec3
    matrix: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, scale: _Optional[float] = ..., rotation: _Optional[_Union[Quaternion, _Mapping]] = ..., translation: _Optional[_Union[Vec3, _Mapping]] = ..., matrix: _Optional[_Iterable[float]] = ...) -> None: ...

class Quality(_message.Message):
    __slots__ = ("correspondences", "inliers", "inlier_ratio", "estimated_overlap", "accepted", "reason", "score", "tentative", "confidence", "evidence")
    CORRESPONDENCES_FIELD_NUMBER: _ClassVar[int]
    INLIERS_FIELD_NUMBER: _ClassVar[int]
    INLIER_RATIO_FIELD_NUMBER: _ClassVar[int]
    ESTIMATED_OVERLAP_FIELD_NUMBER: _ClassVar[int]
    ACCEPTED_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    SCORE_FIELD_NUMBER: _ClassVar[int]
    TENTATIVE_FIELD_NUMBER: _ClassVar[int]
    CONFIDENCE_FIELD_NUMBER: _ClassVar[int]
    EVIDENCE_FIELD_NUMBER: _ClassVar[int]
    correspondences: int
    inliers: int
    inlier_ratio: float
    estimated_overlap: float
    accepted: bool
    reason: str
    score: float
    tentative: bool
    confidence: float
    evidence: Evidence
    def __init__(self, correspondences: _Optional[int] = ..., inliers: _Optional[int] = ..., inlier_ratio: _Optional[float] = ..., estimated_overlap: _Optional[float] = ..., accepted: _Optional[bool] = ..., reason: _Optional[str] = ..., score: _Optional[float] = ..., tentative: _Optional[bool] = ..., confidence: _Optional[float] = ..., evidence: _Optional[_Union[Evidence, _Mapping]] = ...) -> None: ...

class Evidence(_message.Message):
    __slots__ = ("tight_score", "normal_agreement", "residual", "free_space_violation", "fitness", "direction_disagreement")
    TIGHT_SCORE_FIELD_NUMBER: _ClassVar[int]
    NORMAL_AGREEMENT_FIELD_NUMBER: _ClassVar[int]
    RESIDUAL_FIELD_NUMBER: _ClassVar[int]
    FREE_SPACE_VIOLATION_FIELD_NUMBER: _ClassVar[int]
    FITNESS_FIELD_NUMBER: _ClassVar[int]
    DIRECTION_DISAGREEMENT_FIELD_NUMBER: _ClassVar[int]
    tight_score: float
    normal_agreement: float
    residual: float
    free_space_violation: float
    fitness: float
    direction_disagreement: float
    def __init__(self, tight_score: _Optional[float] = ..., normal_agreement: _Optional[float] = ..., residual: _Optional[float] = ..., free_space_violation: _Optional[float] = ..., fitness: _Optional[float] = ..., direction_disagreement: _Optional[float] = ...) -> None: ...

class Timing(_message.Message):
    __slots__ = ("stage", "ms")
    STAGE_FIELD_NUMBER: _ClassVar[int]
    MS_FIELD_NUMBER: _ClassVar[int]
    stage: str
    ms: float
    def __init__(self, stage: _Optional[str] = ..., ms: _Optional[float] = ...) -> None: ...

class Candidate(_message.Message):
    __slots__ = ("method", "score", "fitness", "inliers", "error", "kept")
    METHOD_FIELD_NUMBER: _ClassVar[int]
    SCORE_FIELD_NUMBER: _ClassVar[int]
    FITNESS_FIELD_NUMBER: _ClassVar[int]
    INLIERS_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    KEPT_FIELD_NUMBER: _ClassVar[int]
    method: str
    score: float
    fitness: float
    inliers: int
    error: str
    kept: bool
    def __init__(self, method: _Optional[str] = ..., score: _Optional[float] = ..., fitness: _Optional[float] = ..., inliers: _Optional[int] = ..., error: _Optional[str] = ..., kept: _Optional[bool] = ...) -> None: ...

class Registration(_message.Message):
    __slots__ = ("id", "source_map_id", "target_map_id", "mode", "method", "model_version", "target_from_source", "quality", "timings", "source_points", "target_points", "created_at_ms", "origin", "candidates", "matcher")
    ID_FIELD_NUMBER: _ClassVar[int]
    SOURCE_MAP_ID_FIELD_NUMBER: _ClassVar[int]
    TARGET_MAP_ID_FIELD_NUMBER: _ClassVar[int]
    MODE_FIELD_NUMBER: _ClassVar[int]
    METHOD_FIELD_NUMBER: _ClassVar[int]
    MODEL_VERSION_FIELD_NUMBER: _ClassVar[int]
    TARGET_FROM_SOURCE_FIELD_NUMBER: _ClassVar[int]
    QUALITY_FIELD_NUMBER: _ClassVar[int]
    TIMINGS_FIELD_NUMBER: _ClassVar[int]
    SOURCE_POINTS_FIELD_NUMBER: _ClassVar[int]
    TARGET_POINTS_FIELD_NUMBER: _ClassVar[int]
    CREATED_AT_MS_FIELD_NUMBER: _ClassVar[int]
    ORIGIN_FIELD_NUMBER: _ClassVar[int]
    CANDIDATES_FIELD_NUMBER: _ClassVar[int]
    MATCHER_FIELD_NUMBER: _ClassVar[int]
    id: str
    source_map_id: str
    target_map_id: str
    mode: str
    method: str
    model_version: str
    target_from_source: Sim3
    quality: Quality
    timings: _containers.RepeatedCompositeFieldContainer[Timing]
    source_points: int
    target_points: int
    created_at_ms: int
    origin: str
    candidates: _containers.RepeatedCompositeFieldContainer[Candidate]
    matcher: str
    def __init__(self, id: _Optional[str] = ..., source_map_id: _Optional[str] = ..., target_map_id: _Optional[str] = ..., mode: _Optional[str] = ..., method: _Optional[str] = ..., model_version: _Optional[str] = ..., target_from_source: _Optional[_Union[Sim3, _Mapping]] = ..., quality: _Optional[_Union[Quality, _Mapping]] = ..., timings: _Optional[_Iterable[_Union[Timing, _Mapping]]] = ..., source_points: _Optional[int] = ..., target_points: _Optional[int] = ..., created_at_ms: _Optional[int] = ..., origin: _Optional[str] = ..., candidates: _Optional[_Iterable[_Union[Candidate, _Mapping]]] = ..., matcher: _Optional[str] = ...) -> None: ...

class RegisterRequest(_message.Message):
    __slots__ = ("source_map_id", "source_cloud", "target_map_id", "target_cloud", "mode", "method", "source_frame", "target_frame")
    SOURCE_MAP_ID_FIELD_NUMBER: _ClassVar[int]
    SOURCE_CLOUD_FIELD_NUMBER: _ClassVar[int]
    TARGET_MAP_ID_FIELD_NUMBER: _ClassVar[int]
    TARGET_CLOUD_FIELD_NUMBER: _ClassVar[int]
    MODE_FIELD_NUMBER: _ClassVar[int]
    METHOD_FIELD_NUMBER: _ClassVar[int]
    ASYNC_FIELD_NUMBER: _ClassVar[int]
    SOURCE_FRAME_FIELD_NUMBER: _ClassVar[int]
    TARGET_FRAME_FIELD_NUMBER: _ClassVar[int]
    source_map_id: str
    source_cloud: PackedCloud
    target_map_id: str
    target_cloud: PackedCloud
    mode: str
    method: str
    source_frame: DeviceFrame
    target_frame: DeviceFrame
    def __init__(self, source_map_id: _Optional[str] = ..., source_cloud: _Optional[_Union[PackedCloud, _Mapping]] = ..., target_map_id: _Optional[str] = ..., target_cloud: _Optional[_Union[PackedCloud, _Mapping]] = ..., mode: _Optional[str] = ..., method: _Optional[str] = ..., source_frame: _Optional[_Union[DeviceFrame, _Mapping]] = ..., target_frame: _Optional[_Union[DeviceFrame, _Mapping]] = ..., **kwargs) -> None: ...

class RegisterResponse(_message.Message):
    __slots__ = ("job", "registration")
    JOB_FIELD_NUMBER: _ClassVar[int]
    REGISTRATION_FIELD_NUMBER: _ClassVar[int]
    job: Job
    registration: Registration
    def __init__(self, job: _Optional[_Union[Job, _Mapping]] = ..., registration: _Optional[_Union[Registration, _Mapping]] = ...) -> None: ...

class GetRegistrationRequest(_message.Message):
    __slots__ = ("id",)
    ID_FIELD_NUMBER: _ClassVar[int]
    id: str
    def __init__(self, id: _Optional[str] = ...) -> None: ...

class Job(_message.Message):
    __slots__ = ("id", "state", "attempts", "error", "registration_id", "created_at_ms", "updated_at_ms", "kind", "source_map_id", "target_map_id", "tenant_id", "max_attempts")
    ID_FIELD_NUMBER: _ClassVar[int]
    STATE_FIELD_NUMBER: _ClassVar[int]
    ATTEMPTS_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    REGISTRATION_ID_FIELD_NUMBER: _ClassVar[int]
    CREATED_AT_MS_FIELD_NUMBER: _ClassVar[int]
    UPDATED_AT_MS_FIELD_NUMBER: _ClassVar[int]
    KIND_FIELD_NUMBER: _ClassVar[int]
    SOURCE_MAP_ID_FIELD_NUMBER: _ClassVar[int]
    TARGET_MAP_ID_FIELD_NUMBER: _ClassVar[int]
    TENANT_ID_FIELD_NUMBER: _ClassVar[int]
    MAX_ATTEMPTS_FIELD_NUMBER: _ClassVar[int]
    id: str
    state: str
    attempts: int
    error: str
    registration_id: str
    created_at_ms: int
    updated_at_ms: int
    kind: str
    source_map_id: str
    target_map_id: str
    tenant_id: str
    max_attempts: int
    def __init__(self, id: _Optional[str] = ..., state: _Optional[str] = ..., attempts: _Optional[int] = ..., error: _Optional[str] = ..., registration_id: _Optional[str] = ..., created_at_ms: _Optional[int] = ..., updated_at_ms: _Optional[int] = ..., kind: _Optional[str] = ..., source_map_id: _Optional[str] = ..., target_map_id: _Optional[str] = ..., tenant_id: _Optional[str] = ..., max_attempts: _Optional[int] = ...) -> None: ...

class GetJobRequest(_message.Message):
    __slots__ = ("id",)
    ID_FIELD_NUMBER: _ClassVar[int]
    id: str
    def __init__(self, id: _Optional[str] = ...) -> None: ...

class ListJobsRequest(_message.Message):
    __slots__ = ("page_size", "page_token", "state", "map_id", "tenant_id")
    PAGE_SIZE_FIELD_NUMBER: _ClassVar[int]
    PAGE_TOKEN_FIELD_NUMBER: _ClassVar[int]
    STATE_FIELD_NUMBER: _ClassVar[int]
    MAP_ID_FIELD_NUMBER: _ClassVar[int]
    TENANT_ID_FIELD_NUMBER: _ClassVar[int]
    page_size: int
    page_token: str
    state: str
    map_id: str
    tenant_id: str
    def __init__(self, page_size: _Optional[int] = ..., page_token: _Optional[str] = ..., state: _Optional[str] = ..., map_id: _Optional[str] = ..., tenant_id: _Optional[str] = ...) -> None: ...

class ListJobsResponse(_message.Message):
    __slots__ = ("jobs", "next_page_token")
    JOBS_FIELD_NUMBER: _ClassVar[int]
    NEXT_PAGE_TOKEN_FIELD_NUMBER: _ClassVar[int]
    jobs: _containers.RepeatedCompositeFieldContainer[Job]
    next_page_token: str
    def __init__(self, jobs: _Optional[_Iterable[_Union[Job, _Mapping]]] = ..., next_page_token: _Optional[str] = ...) -> None: ...

class GraphNode(_message.Message):
    __slots__ = ("map_id", "name", "component_id", "component_from_map", "geopose")
    MAP_ID_FIELD_NUMBER: _ClassVar[int]
    NAME_FIELD_NUMBER: _ClassVar[int]
    COMPONENT_ID_FIELD_NUMBER: _ClassVar[int]
    COMPONENT_FROM_MAP_FIELD_NUMBER: _ClassVar[int]
    GEOPOSE_FIELD_NUMBER: _ClassVar[int]
    map_id: str
    name: str
    component_id: str
    component_from_map: Sim3
    geopose: GeoPose
    def __init__(self, map_id: _Optional[str] = ..., name: _Optional[str] = ..., component_id: _Optional[str] = ..., component_from_map: _Optional[_Union[Sim3, _Mapping]] = ..., geopose: _Optional[_Union[GeoPose, _Mapping]] = ...) -> None: ...

class GeoPose(_message.Message):
    __slots__ = ("latitude_deg", "longitude_deg", "height_m", "quaternion", "scale")
    LATITUDE_DEG_FIELD_NUMBER: _ClassVar[int]
    LONGITUDE_DEG_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_M_FIELD_NUMBER: _ClassVar[int]
    QUATERNION_FIELD_NUMBER: _ClassVar[int]
    SCALE_FIELD_NUMBER: _ClassVar[int]
    latitude_deg: float
    longitude_deg: float
    height_m: float
    quaternion: Quaternion
    scale: float
    def __init__(self, latitude_deg: _Optional[float] = ..., longitude_deg: _Optional[float] = ..., height_m: _Optional[float] = ..., quaternion: _Optional[_Union[Quaternion, _Mapping]] = ..., scale: _Optional[float] = ...) -> None: ...

class Georeference(_message.Message):
    __slots__ = ("origin_latitude_deg", "origin_longitude_deg", "origin_height_m", "enu_from_component", "rms_m", "hints")
    ORIGIN_LATITUDE_DEG_FIELD_NUMBER: _ClassVar[int]
    ORIGIN_LONGITUDE_DEG_FIELD_NUMBER: _ClassVar[int]
    ORIGIN_HEIGHT_M_FIELD_NUMBER: _ClassVar[int]
    ENU_FROM_COMPONENT_FIELD_NUMBER: _ClassVar[int]
    RMS_M_FIELD_NUMBER: _ClassVar[int]
    HINTS_FIELD_NUMBER: _ClassVar[int]
    origin_latitude_deg: float
    origin_longitude_deg: float
    origin_height_m: float
    enu_from_component: Sim3
    rms_m: float
    hints: int
    def __init__(self, origin_latitude_deg: _Optional[float] = ..., origin_longitude_deg: _Optional[float] = ..., origin_height_m: _Optional[float] = ..., enu_from_component: _Optional[_Union[Sim3, _Mapping]] = ..., rms_m: _Optional[float] = ..., hints: _Optional[int] = ...) -> None: ...

class GraphEdge(_message.Message):
    __slots__ = ("registration_id", "source_map_id", "target_map_id", "target_from_source", "quality", "status", "residual_rotation_deg", "residual_translation", "residual_log_scale", "support", "reason")
    REGISTRATION_ID_FIELD_NUMBER: _ClassVar[int]
    SOURCE_MAP_ID_FIELD_NUMBER: _ClassVar[int]
    TARGET_MAP_ID_FIELD_NUMBER: _ClassVar[int]
    TARGET_FROM_SOURCE_FIELD_NUMBER: _ClassVar[int]
    QUALITY_FIELD_NUMBER: _ClassVar[int]
    STATUS_FIELD_NUMBER: _ClassVar[int]
    RESIDUAL_ROTATION_DEG_FIELD_NUMBER: _ClassVar[int]
    RESIDUAL_TRANSLATION_FIELD_NUMBER: _ClassVar[int]
    RESIDUAL_LOG_SCALE_FIELD_NUMBER: _ClassVar[int]
    SUPPORT_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    registration_id: str
    source_map_id: str
    target_map_id: str
    target_from_source: Sim3
    quality: Quality
    status: str
    residual_rotation_deg: float
    residual_translation: float
    residual_log_scale: float
    support: int
    reason: str
    def __init__(self, registration_id: _Optional[str] = ..., source_map_id: _Optional[str] = ..., target_map_id: _Optional[str] = ..., target_from_source: _Optional[_Union[Sim3, _Mapping]] = ..., quality: _Optional[_Union[Quality, _Mapping]] = ..., status: _Optional[str] = ..., residual_rotation_deg: _Optional[float] = ..., residual_translation: _Optional[float] = ..., residual_log_scale: _Optional[float] = ..., support: _Optional[int] = ..., reason: _Optional[str] = ...) -> None: ...

class Component(_message.Message):
    __slots__ = ("id", "anchor_map_id", "map_ids", "averaged", "georeference")
    ID_FIELD_NUMBER: _ClassVar[int]
    ANCHOR_MAP_ID_FIELD_NUMBER: _ClassVar[int]
    MAP_IDS_FIELD_NUMBER: _ClassVar[int]
    AVERAGED_FIELD_NUMBER: _ClassVar[int]
    GEOREFERENCE_FIELD_NUMBER: _ClassVar[int]
    id: str
    anchor_map_id: str
    map_ids: _containers.RepeatedScalarFieldContainer[str]
    averaged: bool
    georeference: Georeference
    def __init__(self, id: _Optional[str] = ..., anchor_map_id: _Optional[str] = ..., map_ids: _Optional[_Iterable[str]] = ..., averaged: _Optional[bool] = ..., georeference: _Optional[_Union[Georeference, _Mapping]] = ...) -> None: ...

class Graph(_message.Message):
    __slots__ = ("tenant_id", "nodes", "edges", "components")
    TENANT_ID_FIELD_NUMBER: _ClassVar[int]
    NODES_FIELD_NUMBER: _ClassVar[int]
    EDGES_FIELD_NUMBER: _ClassVar[int]
    COMPONENTS_FIELD_NUMBER: _ClassVar[int]
    tenant_id: str
    nodes: _containers.RepeatedCompositeFieldContainer[GraphNode]
    edges: _containers.RepeatedCompositeFieldContainer[GraphEdge]
    components: _containers.RepeatedCompositeFieldContainer[Component]
    def __init__(self, tenant_id: _Optional[str] = ..., nodes: _Optional[_Iterable[_Union[GraphNode, _Mapping]]] = ..., edges: _Optional[_Iterable[_Union[GraphEdge, _Mapping]]] = ..., components: _Optional[_Iterable[_Union[Component, _Mapping]]] = ...) -> None: ...

class GetGraphRequest(_message.Message):
    __slots__ = ("tenant_id",)
    TENANT_ID_FIELD_NUMBER: _ClassVar[int]
    tenant_id: str
    def __init__(self, tenant_id: _Optional[str] = ...) -> None: ...

class GetGraphResponse(_message.Message):
    __slots__ = ("graphs",)
    GRAPHS_FIELD_NUMBER: _ClassVar[int]
    graphs: _containers.RepeatedCompositeFieldContainer[Graph]
    def __init__(self, graphs: _Optional[_Iterable[_Union[Graph, _Mapping]]] = ...) -> None: ...

class WatchGraphRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class GraphEvent(_message.Message):
    __slots__ = ("kind", "map_id", "registration_id", "graph")
    KIND_FIELD_NUMBER: _ClassVar[int]
    MAP_ID_FIELD_NUMBER: _ClassVar[int]
    REGISTRATION_ID_FIELD_NUMBER: _ClassVar[int]
    GRAPH_FIELD_NUMBER: _ClassVar[int]
    kind: str
    map_id: str
    registration_id: str
    graph: Graph
    def __init__(self, kind: _Optional[str] = ..., map_id: _Optional[str] = ..., registration_id: _Optional[str] = ..., graph: _Optional[_Union[Graph, _Mapping]] = ...) -> None: ...
