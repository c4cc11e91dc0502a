//! Procedural scene geometry: solid primitives (for occlusion), their sampleable surfaces and
//! texture-like feature densities.
//!
//! World frame: metres, z up, the ground is the plane z = 0.

use std::f64::consts::PI;

use nalgebra::{Matrix3, Point3, Rotation3, Vector3};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

/// A solid that occludes rays.
#[derive(Debug, Clone)]
pub(crate) enum Solid {
    /// Box standing on the ground: centre of its volume, half extents along its local axes,
    /// `world_from_local` rotation (a yaw about z).
    Block {
        centre: Vector3<f64>,
        half: Vector3<f64>,
        world_from_local: Matrix3<f64>,
    },
    /// Vertical cylinder on the ground: axis at `centre_xy`, from z = 0 to `height`.
    Cylinder {
        centre_xy: [f64; 2],
        radius: f64,
        height: f64,
    },
    /// Sphere.
    Ball { centre: Vector3<f64>, radius: f64 },
}

impl Solid {
    /// Centre and radius of a bounding sphere.
    pub(crate) fn bounds(&self) -> (Vector3<f64>, f64) {
        match self {
            Solid::Block { centre, half, .. } => (*centre, half.norm()),
            Solid::Cylinder {
                centre_xy,
                radius,
                height,
            } => (
                Vector3::new(centre_xy[0], centre_xy[1], height / 2.0),
                (radius * radius + height * height / 4.0).sqrt(),
            ),
            Solid::Ball { centre, radius } => (*centre, *radius),
        }
    }

    /// Smallest ray parameter `t >= 0` where the ray `o + t·d` (d unit) enters the solid.
    pub(crate) fn entry(&self, o: &Vector3<f64>, d: &Vector3<f64>) -> Option<f64> {
        match self {
            Solid::Block {
                centre,
                half,
                world_from_local,
            } => {
                let lo = world_from_local.transpose() * (o - centre);
                let ld = world_from_local.transpose() * d;
                let (mut t_near, mut t_far) = (f64::NEG_INFINITY, f64::INFINITY);
                for k in 0..3 {
                    if ld[k].abs() < 1e-15 {
                        if lo[k].abs() > half[k] {
                            return None;
                        }
                        continue;
                    }
                    let t1 = (-half[k] - lo[k]) / ld[k];
                    let t2 = (half[k] - lo[k]) / ld[k];
                    t_near = t_near.max(t1.min(t2));
                    t_far = t_far.min(t1.max(t2));
                }
                (t_near <= t_far && t_far >= 0.0).then_some(t_near.max(0.0))
            }
            Solid::Cylinder {
                centre_xy,
                radius,
                height,
            } => {
                let (ox, oy) = (o.x - centre_xy[0], o.y - centre_xy[1]);
                let mut best: Option<f64> = None;
                let a = d.x * d.x + d.y * d.y;
                if a > 1e-15 {
                    let b = ox * d.x + oy * d.y;
                    let c = ox * ox + oy * oy - radius * radius;
                    let disc = b * b - a * c;
                    if disc >= 0.0 {
                        let t = (-b - disc.sqrt()) / a;
                        let z = o.z + t * d.z;
                        if t >= 0.0 && (0.0..=*height).contains(&z) {
                            best = Some(t);
                        }
                    }
                }
                if d.z.abs() > 1e-15 {
                    let t = (height - o.z) / d.z;
                    let (x, y) = (ox + t * d.x, oy + t * d.y);
                    if t >= 0.0 && x * x + y * y <= radius * radius {
                        best = Some(best.map_or(t, |b| b.min(t)));
                    }
                }
                best
            }
            Solid::Ball { centre, radius } => {
                let oc = o - centre;
                let b = oc.dot(d);
                let c = oc.norm_squared() - radius * radius;
                let disc = b * b - c;
                if disc < 0.0 {
                    return None;
                }
                let t = -b - disc.sqrt();
                (t >= 0.0).then_some(t)
            }
        }
    }

    /// True when the point (x, y) on the ground lies under the solid's footprint.
    pub(crate) fn covers_ground(&self, x: f64, y: f64) -> bool {
        match self {
            Solid::Block {
                centre,
                half,
                world_from_local,
            } => {
                let l =
                    world_from_local.transpose() * Vector3::new(x - centre.x, y - centre.y, 0.0);
                l.x.abs() <= half.x && l.y.abs() <= half.y
            }
            Solid::Cylinder {
                centre_xy, radius, ..
            } => (x - centre_xy[0]).powi(2) + (y - centre_xy[1]).powi(2) <= radius * radius,
            Solid::Ball { .. } => false,
        }
    }
}

/// How features are distributed on a surface (density in (0, 1] over metric surface coords).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Texture {
    /// Building wall: a grid of windows (floor height, column width); dense at window frames,
    /// sparse on glass and plain wall, denser storefront band at street level.
    Facade { floor: f64, column: f64 },
    /// Paving-like low-frequency modulation.
    Ground,
    /// Roofs: uniformly sparse.
    Roof,
    /// Painted objects: stripes.
    Stripes,
}

impl Texture {
    /// Acceptance probability of a candidate at metric surface coordinates (mu, mv).
    fn density(&self, mu: f64, mv: f64) -> f64 {
        match *self {
            Texture::Facade { floor, column } => {
                if mv < 3.0 {
                    return 0.6;
                }
                let fu = (mu / column).fract();
                let fv = (mv / floor).fract();
                let (wu0, wu1, wv0, wv1) = (0.2, 0.8, 0.3, 0.8);
                let band_u = 0.15 / column;
                let band_v = 0.15 / floor;
                let inside = fu > wu0 && fu < wu1 && fv > wv0 && fv < wv1;
                let near_frame = (fu - wu0).abs() < band_u
                    || (fu - wu1).abs() < band_u
                    || (fv - wv0).abs() < band_v
                    || (fv - wv1).abs() < band_v;
                let in_frame_span = fu > wu0 - band_u
                    && fu < wu1 + band_u
                    && fv > wv0 - band_v
                    && fv < wv1 + band_v;
                if near_frame && in_frame_span {
                    1.0
                } else if inside {
                    0.08
                } else {
                    0.22
                }
            }
            Texture::Ground => {
                let s = (mu * 0.9).sin() * (mv * 0.7).sin() + 0.5 * (mu * 0.23 + mv * 0.31).sin();
                0.1 + 0.35 * (0.5 + 0.33 * s).clamp(0.0, 1.0)
            }
            Texture::Roof => 0.2,
            Texture::Stripes => {
                if (mv * 3.0).sin() > 0.2 {
                    0.9
                } else {
                    0.2
                }
            }
        }
    }
}

/// A sampleable surface patch, parametrised over (u, v) ∈ [0, 1]².
#[derive(Debug, Clone)]
pub(crate) enum Surface {
    /// Rectangle `origin + u·len_u·axis_u + v·len_v·axis_v` with outward unit `normal`.
    Rect {
        origin: Vector3<f64>,
        axis_u: Vector3<f64>,
        axis_v: Vector3<f64>,
        len_u: f64,
        len_v: f64,
        normal: Vector3<f64>,
    },
    /// Side of a vertical cylinder.
    CylinderSide {
        centre_xy: [f64; 2],
        radius: f64,
        height: f64,
    },
    /// Top disc of a vertical cylinder.
    CylinderTop {
        centre_xy: [f64; 2],
        radius: f64,
        height: f64,
    },
    /// Whole sphere (the part below the ground is rejected by the sampler).
    Sphere { centre: Vector3<f64>, radius: f64 },
}

/// A surface with its texture, sampling weight and colour.
#[derive(Debug, Clone)]
pub(crate) struct Patch {
    pub surface: Surface,
    pub texture: Texture,
    /// Multiplies the area when allocating samples (how "textured" the material is).
    pub weight: f64,
    pub rgb: [u8; 3],
    /// True for the ground: samples under a solid's footprint are rejected.
    pub is_ground: bool,
}

impl Surface {
    fn area(&self) -> f64 {
        match *self {
            Surface::Rect { len_u, len_v, .. } => len_u * len_v,
            Surface::CylinderSide { radius, height, .. } => 2.0 * PI * radius * height,
            Surface::CylinderTop { radius, .. } => PI * radius * radius,
            Surface::Sphere { radius, .. } => 4.0 * PI * radius * radius,
        }
    }

    /// Metric extents of the (u, v) parametrisation (for textures and clusters).
    fn metric(&self) -> (f64, f64) {
        match *self {
            Surface::Rect { len_u, len_v, .. } => (len_u, len_v),
            Surface::CylinderSide { radius, height, .. } => (2.0 * PI * radius, height),
            Surface::CylinderTop { radius, .. } => (2.0 * PI * radius, radius),
            Surface::Sphere { radius, .. } => (2.0 * PI * radius, PI * radius),
        }
    }

    /// Point and outward unit normal at (u, v).
    fn at(&self, u: f64, v: f64) -> (Vector3<f64>, Vector3<f64>) {
        match *self {
            Surface::Rect {
                origin,
                axis_u,
                axis_v,
                len_u,
                len_v,
                normal,
            } => (origin + axis_u * (u * len_u) + axis_v * (v * len_v), normal),
            Surface::CylinderSide {
                centre_xy,
                radius,
                height,
            } => {
                let a = 2.0 * PI * u;
                let n = Vector3::new(a.cos(), a.sin(), 0.0);
                (
                    Vector3::new(centre_xy[0], centre_xy[1], v * height) + n * radius,
                    n,
                )
            }
            Surface::CylinderTop {
                centre_xy,
                radius,
                height,
            } => {
                let a = 2.0 * PI * u;
                let r = radius * v.sqrt();
                (
                    Vector3::new(
                        centre_xy[0] + r * a.cos(),
                        centre_xy[1] + r * a.sin(),
                        height,
                    ),
                    Vector3::z(),
                )
            }
            Surface::Sphere { centre, radius } => {
                let a = 2.0 * PI * u;
                let z = 1.0 - 2.0 * v;
                let rho = (1.0 - z * z).max(0.0).sqrt();
                let n = Vector3::new(rho * a.cos(), rho * a.sin(), z);
                (centre + n * radius, n)
            }
        }
    }
}

/// A candidate feature location on a surface.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Sample {
    pub p: Point3<f64>,
    pub normal: Vector3<f64>,
    pub rgb: [u8; 3],
}

/// The static scene: solids (occluders) and patches (feature surfaces).
#[derive(Debug, Clone, Default)]
pub(crate) struct World {
    pub solids: Vec<Solid>,
    pub patches: Vec<Patch>,
}

impl World {
    /// Adds a box standing on the ground with its four facades and roof.
    pub(crate) fn add_building(
        &mut self,
        centre_xy: [f64; 2],
        half_xy: [f64; 2],
        height: f64,
        yaw: f64,
        rng: &mut ChaCha8Rng,
    ) {
        let rot = *Rotation3::from_euler_angles(0.0, 0.0, yaw).matrix();
        let centre = Vector3::new(centre_xy[0], centre_xy[1], height / 2.0);
        let half = Vector3::new(half_xy[0], half_xy[1], height / 2.0);
        self.solids.push(Solid::Block {
            centre,
            half,
            world_from_local: rot,
        });
        let floor = rng.random_range(2.8..3.6);
        let column = rng.random_range(2.0..3.5);
        let base = [
            rng.random_range(120..220),
            rng.random_range(100..200),
            rng.random_range(90..180),
        ];
        let ex = rot.column(0).into_owned();
        let ey = rot.column(1).into_owned();
        let ez = Vector3::z();
        // Four walls: (outward normal, along-wall axis, half length along it, half depth).
        let walls = [
            (ex, ey, half.y, half.x),
            (-ex, -ey, half.y, half.x),
            (ey, -ex, half.x, half.y),
            (-ey, ex, half.x, half.y),
        ];
        let ground_centre = Vector3::new(centre_xy[0], centre_xy[1], 0.0);
        for (n, along, half_len, half_depth) in walls {
            self.patches.push(Patch {
                surface: Surface::Rect {
                    origin: ground_centre + n * half_depth - along * half_len,
                    axis_u: along,
                    axis_v: ez,
                    len_u: 2.0 * half_len,
                    len_v: height,
                    normal: n,
                },
                texture: Texture::Facade { floor, column },
                weight: 1.0,
                rgb: base,
                is_ground: false,
            });
        }
        self.patches.push(Patch {
            surface: Surface::Rect {
                origin: ground_centre + ez * height - ex * half.x - ey * half.y,
                axis_u: ex,
                axis_v: ey,
                len_u: 2.0 * half.x,
                len_v: 2.0 * half.y,
                normal: ez,
            },
            texture: Texture::Roof,
            weight: 0.5,
            rgb: [90, 90, 95],
            is_ground: false,
        });
    }

    pub(crate) fn add_cylinder(&mut self, centre_xy: [f64; 2], radius: f64, height: f64) {
        self.solids.push(Solid::Cylinder {
            centre_xy,
            radius,
            height,
        });
        let rgb = [200, 60, 50];
        self.patches.push(Patch {
            surface: Surface::CylinderSide {
                centre_xy,
                radius,
                height,
            },
            texture: Texture::Stripes,
            weight: 1.5,
            rgb,
            is_ground: false,
        });
        self.patches.push(Patch {
            surface: Surface::CylinderTop {
                centre_xy,
                radius,
                height,
            },
            texture: Texture::Roof,
            weight: 1.0,
            rgb,
            is_ground: false,
        });
    }

    pub(crate) fn add_sphere(&mut self, centre: Vector3<f64>, radius: f64) {
        self.solids.push(Solid::Ball { centre, radius });
        self.patches.push(Patch {
            surface: Surface::Sphere { centre, radius },
            texture: Texture::Stripes,
            weight: 1.5,
            rgb: [60, 90, 200],
            is_ground: false,
        });
    }

    /// The ground as the axis-aligned rectangle `[min, max]` of the plane z = 0.
    pub(crate) fn add_ground_rect(&mut self, min: [f64; 2], max: [f64; 2]) {
        self.patches.push(Patch {
            surface: Surface::Rect {
                origin: Vector3::new(min[0], min[1], 0.0),
                axis_u: Vector3::x(),
                axis_v: Vector3::y(),
                len_u: (max[0] - min[0]).max(0.0),
                len_v: (max[1] - min[1]).max(0.0),
                normal: Vector3::z(),
            },
            texture: Texture::Ground,
            weight: 0.35,
            rgb: [110, 110, 100],
            is_ground: true,
        });
    }

    /// True when the segment from `from` to `to` is blocked by a solid before reaching `to`
    /// (relative tolerance so that a point on the entry surface itself is not self-occluded).
    pub(crate) fn occluded(&self, from: &Vector3<f64>, to: &Vector3<f64>) -> bool {
        let seg = to - from;
        let len = seg.norm();
        if len <= 0.0 {
            return false;
        }
        let d = seg / len;
        let limit = len - (1e-6 * len + 1e-6);
        self.solids.iter().any(|s| {
            let (c, r) = s.bounds();
            // Bounding-sphere prefilter: distance from the centre to the segment.
            let along = (c - from).dot(&d).clamp(0.0, len);
            if (from + d * along - c).norm() > r {
                return false;
            }
            s.entry(from, &d).is_some_and(|t| t < limit)
        })
    }

    /// True when a solid stands on the ground point `(x, y)`.
    pub(crate) fn covers_ground(&self, x: f64, y: f64) -> bool {
        self.solids.iter().any(|s| s.covers_ground(x, y))
    }

    fn valid_sample(&self, patch: &Patch, p: &Vector3<f64>) -> bool {
        if p.z < -1e-9 {
            return false;
        }
        !(patch.is_ground && self.covers_ground(p.x, p.y))
    }

    /// Draws `count` feature locations: `cluster_fraction` of them in Gaussian clusters
    /// (`clusters` centres, σ 0.2–0.8 m), the rest by area × weight with texture-driven
    /// rejection. Attempts are bounded, so fewer samples may come back for odd geometry.
    pub(crate) fn sample(
        &self,
        count: usize,
        cluster_fraction: f64,
        clusters: usize,
        rng: &mut ChaCha8Rng,
    ) -> Vec<Sample> {
        let mut out = Vec::with_capacity(count);
        if self.patches.is_empty() || count == 0 {
            return out;
        }
        let weights: Vec<f64> = self
            .patches
            .iter()
            .map(|p| (p.surface.area() * p.weight).max(0.0))
            .collect();
        let total: f64 = weights.iter().sum();
        if !(total > 0.0 && total.is_finite()) {
            return out;
        }
        let pick_patch = |rng: &mut ChaCha8Rng| -> usize {
            let mut x = rng.random_range(0.0..total);
            for (i, w) in weights.iter().enumerate() {
                if x < *w {
                    return i;
                }
                x -= w;
            }
            weights.len() - 1
        };
        let n_cluster = if clusters == 0 {
            0
        } else {
            ((count as f64) * cluster_fraction.clamp(0.0, 1.0)).round() as usize
        };
        let n_uniform = count - n_cluster;

        let mut attempts = 0usize;
        let max_attempts = 60 * count + 1000;
        while out.len() < n_uniform && attempts < max_attempts {
            attempts += 1;
            let patch = &self.patches[pick_patch(rng)];
            let (u, v): (f64, f64) = (rng.random(), rng.random());
            let (mu, mv) = patch.surface.metric();
            if rng.random::<f64>() > patch.texture.density(u * mu, v * mv) {
                continue;
            }
            let (p, n) = patch.surface.at(u, v);
            if self.valid_sample(patch, &p) {
                out.push(Sample {
                    p: Point3::from(p),
                    normal: n,
                    rgb: jitter_rgb(patch.rgb, rng),
                });
            }
        }

        if n_cluster > 0 {
            let centres: Vec<(usize, f64, f64, f64)> = (0..clusters)
                .map(|_| {
                    let i = pick_patch(rng);
                    (i, rng.random(), rng.random(), rng.random_range(0.2..0.8))
                })
                .collect();
            let mut attempts = 0usize;
            let target = out.len() + n_cluster;
            while out.len() < target && attempts < 20 * n_cluster + 1000 {
                attempts += 1;
                let (i, u0, v0, sigma) = centres[rng.random_range(0..centres.len())];
                let patch = &self.patches[i];
                let (mu, mv) = patch.surface.metric();
                let du: f64 = StandardNormal.sample(rng);
                let dv: f64 = StandardNormal.sample(rng);
                let (u, v) = (
                    u0 + du * sigma / mu.max(1e-9),
                    v0 + dv * sigma / mv.max(1e-9),
                );
                if !(0.0..=1.0).contains(&u) || !(0.0..=1.0).contains(&v) {
                    continue;
                }
                let (p, n) = patch.surface.at(u, v);
                if self.valid_sample(patch, &p) {
                    out.push(Sample {
                        p: Point3::from(p),
                        normal: n,
                        rgb: jitter_rgb(patch.rgb, rng),
                    });
                }
            }
        }
        out
    }
}

fn jitter_rgb(rgb: [u8; 3], rng: &mut ChaCha8Rng) -> [u8; 3] {
    rgb.map(|c| (i32::from(c) + rng.random_range(-20..=20)).clamp(0, 255) as u8)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn ray_entries_match_geometry() {
        let block = Solid::Block {
            centre: Vector3::new(0.0, 0.0, 5.0),
            half: Vector3::new(2.0, 3.0, 5.0),
            world_from_local: Matrix3::identity(),
        };
        let o = Vector3::new(-10.0, 0.0, 5.0);
        assert!((block.entry(&o, &Vector3::x()).expect("hits") - 8.0).abs() < 1e-12);
        assert!(block.entry(&o, &-Vector3::x()).is_none());
        let cyl = Solid::Cylinder {
            centre_xy: [0.0, 0.0],
            radius: 1.0,
            height: 4.0,
        };
        let low = Vector3::new(-10.0, 0.0, 2.0);
        assert!((cyl.entry(&low, &Vector3::x()).expect("hits") - 9.0).abs() < 1e-12);
        assert!(
            cyl.entry(&o, &Vector3::x()).is_none(),
            "passes above the cylinder"
        );
        let above = Vector3::new(0.2, 0.0, 10.0);
        assert!((cyl.entry(&above, &-Vector3::z()).expect("cap") - 6.0).abs() < 1e-12);
        let ball = Solid::Ball {
            centre: Vector3::new(0.0, 0.0, 5.0),
            radius: 2.0,
        };
        assert!((ball.entry(&o, &Vector3::x()).expect("hits") - 8.0).abs() < 1e-12);
    }

    #[test]
    fn occlusion_respects_front_and_back_faces() {
        let mut w = World::default();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        w.add_building([0.0, 0.0], [2.0, 2.0], 10.0, 0.0, &mut rng);
        let cam = Vector3::new(-10.0, 0.0, 2.0);
        assert!(
            !w.occluded(&cam, &Vector3::new(-2.0, 0.5, 3.0)),
            "front face visible"
        );
        assert!(
            w.occluded(&cam, &Vector3::new(2.0, 0.5, 3.0)),
            "back face hidden"
        );
        assert!(
            w.occluded(&cam, &Vector3::new(6.0, 0.0, 0.0)),
            "ground behind the box"
        );
    }

    #[test]
    fn samples_lie_on_surfaces_and_avoid_footprints() {
        let mut w = World::default();
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        w.add_ground_rect([-20.0, -20.0], [20.0, 20.0]);
        w.add_building([0.0, 0.0], [3.0, 2.0], 8.0, 0.4, &mut rng);
        w.add_sphere(Vector3::new(8.0, 8.0, 1.0), 1.0);
        let s = w.sample(3000, 0.3, 5, &mut rng);
        assert_eq!(s.len(), 3000);
        for x in &s {
            assert!(x.p.z >= -1e-9);
            if x.p.z.abs() < 1e-9 && x.normal.z > 0.99 {
                assert!(!w.solids[0].covers_ground(x.p.x, x.p.y));
            }
            assert!((x.normal.norm() - 1.0).abs() < 1e-9);
        }
    }
}
