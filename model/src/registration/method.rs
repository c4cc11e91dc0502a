//! The closed sets that name how a registration is computed.
//!
//! - [`Method`] is what a request asks for (`auto`, `fpfh`, `network`, `hybrid`);
//! - [`ResolvedMethod`] is what runs once `auto` is resolved by [`Method::resolve`], the one
//!   resolution rule (the registrar and the server both call it);
//! - [`MatcherKind`] is the matcher whose correspondences produced an estimate (a hybrid
//!   registration runs both and keeps one).
//!
//! Their string forms (lowercase, as in requests, results and the store) are produced and parsed
//! only here.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

/// The registration method a request asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    /// What the loaded model's manifest names in `default_method`; `fpfh` without a model.
    #[default]
    Auto,
    /// The classical matcher: FPFH descriptors and mutual nearest neighbours.
    Fpfh,
    /// The learned matcher (needs a loaded network model).
    Network,
    /// Both matchers, each through RANSAC and ICP; the estimate under which the clouds overlap
    /// more, measured both ways, is kept (needs a loaded network model).
    Hybrid,
}

impl Method {
    /// Every method, in the order help texts list them.
    pub const ALL: [Method; 4] = [Method::Auto, Method::Fpfh, Method::Network, Method::Hybrid];

    /// The name requests use.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Auto => "auto",
            Self::Fpfh => "fpfh",
            Self::Network => "network",
            Self::Hybrid => "hybrid",
        }
    }

    /// The one resolution rule: what runs for this method where `auto` stands for `auto` and
    /// the network model is missing for the reason `network_missing` (`None`: it is loaded).
    /// A method that needs the network where there is none is [`Unavailable`].
    pub fn resolve(
        self,
        auto: ResolvedMethod,
        network_missing: Option<&str>,
    ) -> Result<ResolvedMethod, Unavailable> {
        let resolved = self.concrete().unwrap_or(auto);
        match network_missing {
            Some(why) if resolved.needs_network() => Err(Unavailable {
                method: resolved,
                why: why.to_string(),
            }),
            _ => Ok(resolved),
        }
    }

    /// The method itself when it is not `auto`.
    pub fn concrete(self) -> Option<ResolvedMethod> {
        match self {
            Self::Auto => None,
            Self::Fpfh => Some(ResolvedMethod::Fpfh),
            Self::Network => Some(ResolvedMethod::Network),
            Self::Hybrid => Some(ResolvedMethod::Hybrid),
        }
    }
}

impl fmt::Display for Method {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A method that needs the network model asked for (or meant by `auto`) where none is loaded.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("registration method \"{method}\" is not available: {why}")]
pub struct Unavailable {
    pub method: ResolvedMethod,
    /// Why the model is missing.
    pub why: String,
}

/// A name that is not one of [`Method::ALL`] (or, for [`MatcherKind`], not a matcher).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown {what} {given:?} (expected one of: {expected})")]
pub struct UnknownName {
    pub what: &'static str,
    pub given: String,
    pub expected: &'static str,
}

impl FromStr for Method {
    type Err = UnknownName;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::ALL
            .into_iter()
            .find(|m| m.as_str() == s)
            .ok_or_else(|| UnknownName {
                what: "registration method",
                given: s.to_string(),
                expected: "auto, fpfh, network, hybrid",
            })
    }
}

/// A method with `auto` resolved: what a registrar runs, and what a model's manifest may name
/// as its `default_method`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ResolvedMethod {
    /// The classical matcher alone.
    #[default]
    Fpfh,
    /// The network alone.
    Network,
    /// Both matchers; the better-overlapping estimate is kept.
    Hybrid,
}

impl ResolvedMethod {
    /// The name requests and results use.
    pub fn as_str(self) -> &'static str {
        self.method().as_str()
    }

    /// The request method that names exactly this.
    pub fn method(self) -> Method {
        match self {
            Self::Fpfh => Method::Fpfh,
            Self::Network => Method::Network,
            Self::Hybrid => Method::Hybrid,
        }
    }

    /// Whether it needs the network model loaded.
    pub fn needs_network(self) -> bool {
        !matches!(self, Self::Fpfh)
    }
}

impl fmt::Display for ResolvedMethod {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for ResolvedMethod {
    type Err = UnknownName;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.parse::<Method>() {
            Ok(m) => m.concrete().ok_or(()),
            Err(_) => Err(()),
        }
        .map_err(|()| UnknownName {
            what: "resolved registration method",
            given: s.to_string(),
            expected: "fpfh, network, hybrid",
        })
    }
}

/// The matcher whose correspondences produced an estimate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum MatcherKind {
    Fpfh,
    Network,
}

impl MatcherKind {
    /// The name results use.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Fpfh => "fpfh",
            Self::Network => "network",
        }
    }
}

impl fmt::Display for MatcherKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for MatcherKind {
    type Err = UnknownName;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        [Self::Fpfh, Self::Network]
            .into_iter()
            .find(|m| m.as_str() == s)
            .ok_or_else(|| UnknownName {
                what: "matcher",
                given: s.to_string(),
                expected: "fpfh, network",
            })
    }
}

/// How a registration was computed, as recorded with it: the method that ran (`auto` only when
/// it could not be resolved) and, for `hybrid`, the matcher whose estimate was kept.
///
/// Its string form is what the store keeps and the API's `method` field carries: `fpfh`,
/// `network`, `hybrid` (no estimate), `hybrid:fpfh` / `hybrid:network` (both ran, the named
/// one was kept), or `auto`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct RecordedMethod {
    pub method: Method,
    /// Hybrid only: the matcher whose estimate was kept (`None` when neither found one).
    pub kept: Option<MatcherKind>,
}

impl RecordedMethod {
    /// A method recorded before (or without) an estimate.
    pub fn new(method: Method) -> Self {
        Self { method, kept: None }
    }

    /// The matcher whose estimate the registration is: the method's own matcher, or for
    /// `hybrid` the kept one; `None` for `auto` and for a hybrid that kept none.
    pub fn matcher(&self) -> Option<MatcherKind> {
        match self.method {
            Method::Fpfh => Some(MatcherKind::Fpfh),
            Method::Network => Some(MatcherKind::Network),
            Method::Hybrid => self.kept,
            Method::Auto => None,
        }
    }

    /// The string form (see the type's documentation).
    pub fn encode(&self) -> String {
        match (self.method, self.kept) {
            (Method::Hybrid, Some(k)) => format!("hybrid:{k}"),
            (m, _) => m.as_str().to_string(),
        }
    }
}

impl fmt::Display for RecordedMethod {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.encode())
    }
}

impl FromStr for RecordedMethod {
    type Err = UnknownName;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let unknown = || UnknownName {
            what: "recorded registration method",
            given: s.to_string(),
            expected: "auto, fpfh, network, hybrid, hybrid:fpfh, hybrid:network",
        };
        match s.split_once(':') {
            Some(("hybrid", kept)) => Ok(Self {
                method: Method::Hybrid,
                kept: Some(kept.parse().map_err(|_| unknown())?),
            }),
            Some(_) => Err(unknown()),
            None => Ok(Self::new(s.parse().map_err(|_| unknown())?)),
        }
    }
}

impl TryFrom<String> for RecordedMethod {
    type Error = UnknownName;

    fn try_from(s: String) -> Result<Self, Self::Error> {
        s.parse()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_through_str_and_serde() {
        for m in Method::ALL {
            assert_eq!(m.as_str().parse::<Method>(), Ok(m));
            let json = serde_json::to_string(&m).expect("serialises");
            assert_eq!(json, format!("\"{}\"", m.as_str()));
            assert_eq!(serde_json::from_str::<Method>(&json).expect("parses"), m);
        }
        for r in [
            ResolvedMethod::Fpfh,
            ResolvedMethod::Network,
            ResolvedMethod::Hybrid,
        ] {
            assert_eq!(r.as_str().parse::<ResolvedMethod>(), Ok(r));
            assert_eq!(r.method().concrete(), Some(r));
        }
        for k in [MatcherKind::Fpfh, MatcherKind::Network] {
            assert_eq!(k.as_str().parse::<MatcherKind>(), Ok(k));
        }
        assert_eq!(Method::Auto.concrete(), None);
    }

    #[test]
    fn recorded_methods_round_trip_and_name_their_matcher() {
        let cases = [
            ("fpfh", Method::Fpfh, None, Some(MatcherKind::Fpfh)),
            ("network", Method::Network, None, Some(MatcherKind::Network)),
            ("hybrid", Method::Hybrid, None, None),
            (
                "hybrid:fpfh",
                Method::Hybrid,
                Some(MatcherKind::Fpfh),
                Some(MatcherKind::Fpfh),
            ),
            (
                "hybrid:network",
                Method::Hybrid,
                Some(MatcherKind::Network),
                Some(MatcherKind::Network),
            ),
            ("auto", Method::Auto, None, None),
        ];
        for (text, method, kept, matcher) in cases {
            let r: RecordedMethod = text.parse().expect(text);
            assert_eq!(r, RecordedMethod { method, kept });
            assert_eq!(r.matcher(), matcher, "{text}");
            assert_eq!(r.encode(), text);
        }
        for bad in ["hybrid:auto", "fpfh:network", "hybrid:", "", "Hybrid"] {
            assert!(bad.parse::<RecordedMethod>().is_err(), "{bad}");
        }
    }

    #[test]
    fn resolution_follows_auto_and_the_loaded_model() {
        use ResolvedMethod as R;
        for (method, auto, missing, want) in [
            (Method::Auto, R::Hybrid, None, Ok(R::Hybrid)),
            (Method::Auto, R::Fpfh, Some("no model"), Ok(R::Fpfh)),
            (Method::Fpfh, R::Hybrid, Some("no model"), Ok(R::Fpfh)),
            (Method::Network, R::Fpfh, None, Ok(R::Network)),
            (Method::Network, R::Fpfh, Some("no model"), Err(R::Network)),
            (Method::Auto, R::Hybrid, Some("no model"), Err(R::Hybrid)),
            (Method::Hybrid, R::Fpfh, Some("no model"), Err(R::Hybrid)),
        ] {
            let got = method.resolve(auto, missing).map_err(|e| e.method);
            assert_eq!(
                got, want,
                "{method} with auto = {auto}, missing = {missing:?}"
            );
        }
        let e = Method::Network.resolve(ResolvedMethod::Fpfh, Some("library missing"));
        assert_eq!(
            e.unwrap_err().to_string(),
            "registration method \"network\" is not available: library missing"
        );
    }

    #[test]
    fn unknown_names_say_what_is_expected() {
        let e = "ransac".parse::<Method>().unwrap_err().to_string();
        assert_eq!(
            e,
            "unknown registration method \"ransac\" (expected one of: auto, fpfh, network, hybrid)"
        );
        assert!("auto".parse::<ResolvedMethod>().is_err());
        assert!("hybrid".parse::<MatcherKind>().is_err());
        assert!(serde_json::from_str::<Method>("\"FPFH\"").is_err());
    }
}
