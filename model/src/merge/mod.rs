//! Merge layer: from registrations between maps to merged maps.
//!
//! [`descriptor`] finds which stored maps are worth registering a new map against; [`gate`]
//! decides whether one registration is trusted enough to be an edge; [`graph`] turns the
//! accepted edges into components, each map's Sim(3) into its component frame, and a status
//! for every edge; [`closure`] adds loop edges between maps of one component that no
//! registration joins. [`component`] registers a map against a component's merged map (an option
//! of the fleet simulation). [`policy`] ties them into the automatic-merge policy the server
//! runs, and [`simulate`] runs that policy in-process over a fleet of maps.

pub mod closure;
pub mod component;
pub mod confidence;
pub mod descriptor;
pub mod evidence;
pub mod gate;
pub mod georef;
pub mod graph;
pub mod policy;
pub mod retrieval;
pub mod simulate;
