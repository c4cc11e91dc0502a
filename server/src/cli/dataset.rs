//! `colabsfm dataset make|synth`: registration pairs from reconstructions, synthetic scenes.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use model::dataset::synth::{self, Layout, SynthOptions};
use model::dataset::{self, DatasetOptions, ModeChoice};
use model::sfm::formats::colmap;

use super::{progress, Failure};

#[derive(Debug, clap::Subcommand)]
pub enum DatasetCommand {
    /// Cut reconstructions into partial, re-triangulated pairs with ground truth.
    Make(MakeArgs),
    /// Generate synthetic SfM scenes (COLMAP models), optionally cut into pairs too.
    Synth(SynthArgs),
    /// Cut places into short device-session maps, each in its own Sim(3) frame, with a truth
    /// file (each map's place and world_from_map, and which pairs overlap).
    Fleet(super::fleet::FleetDatasetArgs),
    /// Train the place-retrieval vocabulary (k-means words of local FPFH features, with their
    /// idf) on device cuts of some scenes.
    Vocabulary(super::retrieval::VocabularyArgs),
}

#[derive(Debug, clap::Args)]
pub struct MakeArgs {
    /// COLMAP model folders (binary or text), one per scene.
    #[arg(long, num_args = 1.., required = true)]
    pub scenes: Vec<PathBuf>,
    /// Output folder (index.json, one folder per pair).
    #[arg(long)]
    pub out: PathBuf,
    #[command(flatten)]
    pub pairs: PairArgs,
}

#[derive(Debug, clap::Args)]
pub struct PairArgs {
    /// Pairs kept per scene (fewer when a scene cannot give that many).
    #[arg(long, default_value_t = 8)]
    pub pairs_per_scene: usize,
    /// Minimum overlap (τ = 0.1 normalised) of a kept pair.
    #[arg(long, default_value_t = 0.3)]
    pub min_overlap: f64,
    /// Ground-truth transform family: se3, sim3 or both (half the pairs each).
    #[arg(long, default_value = "both")]
    pub mode: String,
    /// Seed of every random choice.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

#[derive(Debug, clap::Args)]
pub struct SynthArgs {
    /// Output folder: one COLMAP model per scene under OUT/scenes/, pairs under OUT/pairs/.
    #[arg(long)]
    pub out: PathBuf,
    /// Number of scenes.
    #[arg(long, default_value_t = 1)]
    pub count: usize,
    /// Use the small preset (fast, for tests).
    #[arg(long, conflicts_with = "vary")]
    pub small: bool,
    /// Draw each scene's shape (layout, size, cameras, noise) from its seed instead of using
    /// one preset (`SynthOptions::varied`): more varied training data.
    #[arg(long)]
    pub vary: bool,
    /// Force every scene's layout (loop, street or landmark), with --vary or a preset.
    #[arg(long)]
    pub layout: Option<String>,
    /// Also cut the scenes into pairs (written to OUT/pairs).
    #[arg(long)]
    pub with_pairs: bool,
    #[command(flatten)]
    pub pairs: PairArgs,
}

impl PairArgs {
    fn options(&self) -> Result<DatasetOptions, Failure> {
        let mode = match self.mode.as_str() {
            "se3" => ModeChoice::Se3,
            "sim3" => ModeChoice::Sim3,
            "both" => ModeChoice::Both,
            other => {
                return Err(Failure::input(format!(
                    "--mode {other:?}: expected se3, sim3 or both"
                )))
            }
        };
        if !(0.0..=1.0).contains(&self.min_overlap) {
            return Err(Failure::input("--min-overlap must lie in [0, 1]"));
        }
        Ok(DatasetOptions {
            pairs_per_scene: self.pairs_per_scene,
            min_overlap: self.min_overlap,
            mode,
            seed: self.seed,
            ..DatasetOptions::default()
        })
    }
}

pub fn run(cmd: DatasetCommand) -> Result<ExitCode, Failure> {
    match cmd {
        DatasetCommand::Fleet(args) => super::fleet::dataset(args),
        DatasetCommand::Vocabulary(args) => super::retrieval::vocabulary(args),
        DatasetCommand::Make(args) => {
            let opts = args.pairs.options()?;
            let scenes = args
                .scenes
                .iter()
                .map(|dir| {
                    let rec = colmap::read_model(dir)
                        .map_err(|e| Failure::input(format!("{}: {e}", dir.display())))?;
                    Ok((scene_name(dir), rec))
                })
                .collect::<Result<Vec<_>, Failure>>()?;
            make_pairs(&scenes, &opts, &args.out)
        }
        DatasetCommand::Synth(args) => {
            let opts = args.pairs.options()?;
            let layout = args
                .layout
                .as_deref()
                .map(str::parse::<Layout>)
                .transpose()
                .map_err(|e| Failure::input(format!("--layout: {e}")))?;
            let preset = if args.small {
                SynthOptions::small()
            } else {
                SynthOptions::default()
            };
            let scenes_dir = args.out.join("scenes");
            let bar = progress(args.count as u64, "synth");
            let mut scenes = Vec::new();
            for i in 0..args.count {
                let seed = args.pairs.seed.wrapping_add(i as u64);
                let mut synth_opts = if args.vary {
                    SynthOptions::varied(seed)
                } else {
                    preset.clone()
                };
                if let Some(layout) = layout {
                    synth_opts.layout = layout;
                }
                let rec = synth::generate(&synth_opts, seed);
                let name = format!("synth_{i:03}");
                let dir = scenes_dir.join(&name);
                colmap::write_binary(&rec, &dir)
                    .map_err(|e| Failure::runtime(format!("{}: {e}", dir.display())))?;
                scenes.push((name, rec));
                bar.inc(1);
            }
            bar.finish_and_clear();
            println!(
                "wrote {} synthetic scene(s) under {}",
                scenes.len(),
                scenes_dir.display()
            );
            if args.with_pairs {
                make_pairs(&scenes, &opts, &args.out.join("pairs"))
            } else {
                Ok(ExitCode::SUCCESS)
            }
        }
    }
}

fn make_pairs(
    scenes: &[(String, model::sfm::Reconstruction)],
    opts: &DatasetOptions,
    out: &Path,
) -> Result<ExitCode, Failure> {
    let bar = progress(scenes.len() as u64, "pairs");
    let mut all = Vec::new();
    for (i, (name, rec)) in scenes.iter().enumerate() {
        bar.set_message(name.clone());
        let scene_opts = DatasetOptions {
            seed: opts.seed.wrapping_add(i as u64),
            ..opts.clone()
        };
        let pairs = dataset::make_pairs(rec, name, &scene_opts)
            .map_err(|e| Failure::input(format!("scene {name}: {e}")))?;
        bar.println(format!("{name}: {} pair(s)", pairs.len()));
        all.extend(pairs);
        bar.inc(1);
    }
    bar.finish_and_clear();
    dataset::write_pairs(out, &all)
        .map_err(|e| Failure::runtime(format!("{}: {e}", out.display())))?;
    println!("wrote {} pair(s) to {}", all.len(), out.display());
    Ok(ExitCode::SUCCESS)
}

/// A scene's name: its folder name, or the parent's when the folder is COLMAP's `sparse/0`.
pub(super) fn scene_name(dir: &Path) -> String {
    let comps: Vec<String> = dir
        .components()
        .filter_map(|c| c.as_os_str().to_str().map(str::to_string))
        .filter(|c| c != "." && !c.is_empty())
        .collect();
    let mut it = comps.iter().rev();
    let mut name = it.next().cloned().unwrap_or_else(|| "scene".into());
    while name.chars().all(|c| c.is_ascii_digit()) || name == "sparse" {
        match it.next() {
            Some(n) => name = n.clone(),
            None => break,
        }
    }
    name
}
