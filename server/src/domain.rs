//! The server's vocabulary shared by `app/` and `store/`: roles of keys, the principal behind
//! a key, why a registration ran, a job's kind and state, the kinds of tenant-owned objects.
//! Each closed set is an enum; the store keeps them as the text `as_str` writes.

/// Role of an API key.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    /// Reads (and, unless read-only, writes) its own tenant's objects.
    User,
    /// Reads every tenant's graph, maps, registrations and jobs; writes (its own tenant's
    /// objects) only when granted.
    Operator,
}

impl Role {
    pub fn as_str(self) -> &'static str {
        match self {
            Role::User => "user",
            Role::Operator => "operator",
        }
    }

    /// The role a stored name stands for.
    pub fn parse(s: &str) -> Option<Self> {
        [Role::User, Role::Operator]
            .into_iter()
            .find(|r| r.as_str() == s)
    }
}

/// Why a registration was run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Origin {
    /// A client asked for it (`Register`, `POST /register`).
    Request,
    /// Automatic merging of an upload.
    Auto,
    /// A loop closure after an upload's registrations (`model::merge::closure`): ICP between
    /// two maps of one component from the pose the component implies; a graph edge that only
    /// closes cycles.
    Closure,
}

impl Origin {
    pub fn as_str(self) -> &'static str {
        match self {
            Origin::Request => "request",
            Origin::Auto => "auto",
            Origin::Closure => "closure",
        }
    }
}
/// Where a job is in its life: `Queued → Running → Done | Failed` (a failed attempt with
/// attempts left, or an expired lease, goes back to `Queued`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JobState {
    Queued,
    Running,
    Done,
    Failed,
}

impl JobState {
    pub fn as_str(self) -> &'static str {
        match self {
            JobState::Queued => "queued",
            JobState::Running => "running",
            JobState::Done => "done",
            JobState::Failed => "failed",
        }
    }

    /// Every state, in life order.
    pub const ALL: [JobState; 4] = [
        JobState::Queued,
        JobState::Running,
        JobState::Done,
        JobState::Failed,
    ];

    /// The state named `s` (as [`JobState::as_str`] writes it).
    pub fn parse(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|state| state.as_str() == s)
    }

    /// Done or failed: the job will not change again.
    pub fn is_finished(self) -> bool {
        matches!(self, JobState::Done | JobState::Failed)
    }
}

/// What a job does.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JobKind {
    /// A requested registration of two maps or inline clouds (request:
    /// [`crate::app::RegisterJob`]). Queued within the queue's bounds (`jobs.queue_capacity`,
    /// `jobs.tenant_queue_capacity`), else refused with 429.
    Register,
    /// An automatic merge registration of a new map against one candidate (the same request,
    /// origin `auto`): the server's own backlog. Never refused and not counted against the
    /// queue's bounds, so an upload is never turned away because other maps are still merging;
    /// it is bounded by the map quota instead (at most `merge.all_candidates_up_to` or
    /// `merge.top_k` jobs per stored map).
    Merge,
}

impl JobKind {
    pub fn as_str(self) -> &'static str {
        match self {
            JobKind::Register => "register",
            JobKind::Merge => "merge",
        }
    }
}

/// The caller behind an API key.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Principal {
    pub tenant_id: String,
    pub tenant_name: String,
    pub role: Role,
    /// Whether the key may upload, delete and register ([`crate::store::KeyInfo::can_write`]).
    pub can_write: bool,
}

/// A kind of tenant-owned object that has an id.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Object {
    Map,
    Registration,
    Job,
}
