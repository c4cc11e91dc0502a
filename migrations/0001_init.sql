-- colabsfm store, version 1. Times are milliseconds since the Unix epoch.
-- Only descriptor-free geometry is stored: no image names, keypoints or descriptors.

CREATE TABLE tenants (
    id          TEXT PRIMARY KEY,
    name        TEXT NOT NULL UNIQUE,
    created_at  INTEGER NOT NULL
);

-- API keys are stored as the hex SHA-256 of the key; the key itself is shown once at creation.
CREATE TABLE api_keys (
    key_hash    TEXT PRIMARY KEY,
    tenant_id   TEXT NOT NULL REFERENCES tenants(id) ON DELETE CASCADE,
    role        TEXT NOT NULL CHECK (role IN ('user', 'operator')),
    label       TEXT NOT NULL DEFAULT '',
    created_at  INTEGER NOT NULL,
    revoked     INTEGER NOT NULL DEFAULT 0
);
CREATE INDEX api_keys_tenant ON api_keys(tenant_id);

-- A map: geometry blob (see server/src/store/codec.rs) and the prepared cache (JSON of
-- model::prepare::Prepared, valid for the options in prepared_options).
CREATE TABLE maps (
    id               TEXT PRIMARY KEY,
    tenant_id        TEXT NOT NULL REFERENCES tenants(id) ON DELETE CASCADE,
    seq              INTEGER NOT NULL,
    name             TEXT NOT NULL,
    format           TEXT NOT NULL,
    num_points       INTEGER NOT NULL,
    num_viewpoints   INTEGER NOT NULL,
    has_normals      INTEGER NOT NULL,
    created_at       INTEGER NOT NULL,
    cloud            BLOB NOT NULL,
    descriptor       TEXT NOT NULL,
    prepared         BLOB,
    prepared_options TEXT
);
CREATE INDEX maps_tenant ON maps(tenant_id, seq);

CREATE TABLE registrations (
    id               TEXT PRIMARY KEY,
    tenant_id        TEXT NOT NULL REFERENCES tenants(id) ON DELETE CASCADE,
    source_map_id    TEXT REFERENCES maps(id) ON DELETE CASCADE,
    target_map_id    TEXT REFERENCES maps(id) ON DELETE CASCADE,
    origin           TEXT NOT NULL,
    mode             TEXT NOT NULL,
    method           TEXT NOT NULL,
    model_version    TEXT NOT NULL,
    scale            REAL NOT NULL,
    qw               REAL NOT NULL,
    qx               REAL NOT NULL,
    qy               REAL NOT NULL,
    qz               REAL NOT NULL,
    tx               REAL NOT NULL,
    ty               REAL NOT NULL,
    tz               REAL NOT NULL,
    correspondences  INTEGER NOT NULL,
    inliers          INTEGER NOT NULL,
    inlier_ratio     REAL NOT NULL,
    overlap          REAL NOT NULL,
    accepted         INTEGER NOT NULL,
    reason           TEXT NOT NULL,
    source_points    INTEGER NOT NULL,
    target_points    INTEGER NOT NULL,
    timings          TEXT NOT NULL,
    created_at       INTEGER NOT NULL
);
CREATE INDEX registrations_tenant ON registrations(tenant_id, accepted);
CREATE INDEX registrations_source ON registrations(source_map_id);
CREATE INDEX registrations_target ON registrations(target_map_id);

-- Persistent job queue: queued -> running (lease_until) -> done | failed.
CREATE TABLE jobs (
    id               TEXT PRIMARY KEY,
    tenant_id        TEXT NOT NULL REFERENCES tenants(id) ON DELETE CASCADE,
    kind             TEXT NOT NULL,
    state            TEXT NOT NULL CHECK (state IN ('queued', 'running', 'done', 'failed')),
    request          BLOB NOT NULL,
    attempts         INTEGER NOT NULL DEFAULT 0,
    max_attempts     INTEGER NOT NULL,
    lease_until      INTEGER,
    error            TEXT NOT NULL DEFAULT '',
    registration_id  TEXT,
    created_at       INTEGER NOT NULL,
    updated_at       INTEGER NOT NULL
);
CREATE INDEX jobs_state ON jobs(state, created_at);

-- Inline clouds of a registration job (slot 0 = source, 1 = target), codec as maps.cloud.
CREATE TABLE job_clouds (
    job_id  TEXT NOT NULL REFERENCES jobs(id) ON DELETE CASCADE,
    slot    INTEGER NOT NULL,
    cloud   BLOB NOT NULL,
    PRIMARY KEY (job_id, slot)
);
