//! ONNX Runtime: the process-wide environment (loaded dynamically from the shared library) and
//! the three graph sessions of one model.

use std::path::PathBuf;
use std::sync::OnceLock;

use ort::environment::{Environment, GlobalThreadPoolOptions};
use ort::session::Session;
use ort::value::{DynValue, Tensor};

use super::inputs::IndexMatrix;
use super::manifest::{Dtype, Manifest, Spec, GRAPHS};
use super::NetworkError;

/// The ONNX Runtime version the project pins (see `scripts/fetch-onnxruntime.sh`).
pub const ONNXRUNTIME_VERSION: &str = "1.31.1";

/// The file name of the pinned ONNX Runtime shared library.
pub fn library_file_name() -> String {
    format!("libonnxruntime.so.{ONNXRUNTIME_VERSION}")
}

/// Where the ONNX Runtime shared library is looked for, in order:
/// 1. `$ORT_DYLIB_PATH` when set and not empty (then only there);
/// 2. next to the running executable, and in `onnxruntime/` beside it or one or two folders up
///    (a binary in `target/release/` or a test in `target/debug/deps/` finds
///    `target/onnxruntime/`, where `scripts/fetch-onnxruntime.sh` writes it);
/// 3. `target/onnxruntime/` under the working directory (the fetch script's location when run
///    from the repository root).
///
/// No path of the build machine is compiled in.
pub fn library_candidates() -> Vec<PathBuf> {
    if let Some(p) = std::env::var_os("ORT_DYLIB_PATH").filter(|p| !p.is_empty()) {
        return vec![PathBuf::from(p)];
    }
    let name = library_file_name();
    let mut out = Vec::new();
    if let Some(dir) = std::env::current_exe()
        .ok()
        .and_then(|e| e.parent().map(PathBuf::from))
    {
        out.push(dir.join(&name));
        let mut up = Some(dir.as_path());
        for _ in 0..3 {
            let Some(d) = up else { break };
            out.push(d.join("onnxruntime").join(&name));
            up = d.parent();
        }
    }
    out.push(PathBuf::from("target").join("onnxruntime").join(&name));
    out
}

/// The ONNX Runtime library that would be loaded: the first of [`library_candidates`] that is
/// a file, or `Err` listing every place looked at.
pub fn library_path() -> Result<PathBuf, String> {
    let candidates = library_candidates();
    candidates
        .iter()
        .find(|p| p.is_file())
        .cloned()
        .ok_or_else(|| {
            let looked: Vec<String> = candidates.iter().map(|p| p.display().to_string()).collect();
            format!(
                "ONNX Runtime library not found (looked at {}; set ORT_DYLIB_PATH, or run \
                 scripts/fetch-onnxruntime.sh)",
                looked.join(", ")
            )
        })
}

/// The environment and the size of its thread pool.
static ENVIRONMENT: OnceLock<Result<(Environment, usize), String>> = OnceLock::new();

/// The process-wide ONNX Runtime environment, created on first use from [`library_path`],
/// with one global intra-op thread pool of `threads` threads (the caller's thread included)
/// that every session of the process shares. Per-session pools would each keep their threads
/// spinning after a run, and on a small machine the next graph's run (coarse, then fine, then
/// the next worker's) competes with them: measured +30 % on the fine graph at 2 threads.
///
/// The first call decides the pool size; later calls asking for another size get the same
/// environment (logged at debug). A failure (library missing or not loadable) is remembered
/// and returned on every call.
pub fn environment(threads: usize) -> Result<&'static Environment, NetworkError> {
    let threads = threads.max(1);
    let result = ENVIRONMENT.get_or_init(|| {
        let path = library_path()?;
        // ort's errors are not Send/Sync: keep their text only.
        let builder = ort::init_from(&path)
            .map_err(|e| format!("cannot load ONNX Runtime from {}: {e}", path.display()))?;
        let pool = GlobalThreadPoolOptions::default()
            .with_intra_threads(threads)
            .and_then(|o| o.with_inter_threads(1))
            .and_then(|o| o.with_spin_control(true))
            .and_then(|o| o.with_flush_to_zero())
            .map_err(|e| format!("cannot configure the ONNX Runtime thread pool: {e}"))?;
        let env = builder
            .with_name("colabsfm")
            .with_global_thread_pool(pool)
            .build()
            .map_err(|e| format!("cannot create the ONNX Runtime environment: {e}"))?;
        Ok((env, threads))
    });
    match result {
        Ok((env, size)) => {
            if *size != threads {
                tracing::debug!(
                    requested = threads,
                    pool = size,
                    "ONNX Runtime thread pool already created"
                );
            }
            Ok(env)
        }
        Err(e) => Err(NetworkError::Runtime(e.clone())),
    }
}

/// Whether sessions opened from now on use ONNX Runtime's CPU memory arena
/// ([`set_memory_arena`]; default on).
static MEMORY_ARENA: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(true);

/// Sets whether the sessions opened after this call keep ONNX Runtime's CPU memory arena: with
/// it, the memory of the largest inference stays reserved by the process for the next one;
/// without it, buffers come from the system allocator and go back when freed.
pub fn set_memory_arena(enabled: bool) {
    MEMORY_ARENA.store(enabled, std::sync::atomic::Ordering::Relaxed);
}

fn memory_arena() -> bool {
    MEMORY_ARENA.load(std::sync::atomic::Ordering::Relaxed)
}

fn ort_err(what: &str) -> impl Fn(ort::Error) -> NetworkError + '_ {
    move |e| NetworkError::Runtime(format!("{what}: {e}"))
}

/// Opens one graph (sha256-checked) and checks its actual input/output names and order against
/// `inputs` / `outputs`.
fn open(
    manifest: &Manifest,
    graph: &str,
    inputs: &[Spec],
    outputs: &[Spec],
    threads: usize,
) -> Result<Session, NetworkError> {
    let env = environment(threads)?;
    let bytes = manifest.read_graph(graph)?;
    // The session runs on the environment's global thread pool (see [`environment`]).
    let builder = Session::builder(env).map_err(ort_err(graph))?;
    let cpu = ort::ep::CPU::default()
        .with_arena_allocator(memory_arena())
        .build();
    let mut builder = builder
        .with_execution_providers([cpu])
        .map_err(|e| NetworkError::Runtime(format!("{graph}: {e}")))?;
    let session = builder.commit_from_memory(&bytes).map_err(ort_err(graph))?;
    for (kind, want, have) in [
        ("input", inputs, session.inputs()),
        ("output", outputs, session.outputs()),
    ] {
        let names: Vec<&str> = have.iter().map(|o| o.name()).collect();
        let expected: Vec<&str> = want.iter().map(|s| s.0).collect();
        if names != expected {
            return Err(NetworkError::Manifest(format!(
                "{graph}.onnx {kind}s are {names:?}, expected {expected:?}"
            )));
        }
    }
    Ok(session)
}

/// A float32 tensor, row-major.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct F32Tensor {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

impl F32Tensor {
    /// A (rows, 3) tensor of points or normals.
    pub fn from_rows3(rows: &[[f32; 3]]) -> Self {
        Self {
            shape: vec![rows.len(), 3],
            data: rows.iter().flatten().copied().collect(),
        }
    }
}

/// A graph input value.
pub enum Input<'a> {
    F32(&'a F32Tensor),
    I64(&'a IndexMatrix),
    I64Vec(&'a [i64]),
}

fn to_value(input: &Input<'_>, name: &str) -> Result<DynValue, NetworkError> {
    let err = ort_err(name);
    Ok(match input {
        Input::F32(t) => Tensor::from_array((t.shape.clone(), t.data.clone()))
            .map_err(err)?
            .into_dyn(),
        Input::I64(m) => Tensor::from_array((vec![m.rows, m.cols], m.data.clone()))
            .map_err(err)?
            .into_dyn(),
        Input::I64Vec(v) => Tensor::from_array((vec![v.len()], v.to_vec()))
            .map_err(err)?
            .into_dyn(),
    })
}

/// The three sessions of one model. `Session::run` takes `&mut self`: one set per matcher.
pub struct Graphs {
    encoder: Session,
    coarse: Session,
    fine: Session,
}

impl Graphs {
    /// Opens the model's three graphs on the process-wide pool of `threads` threads (see
    /// [`environment`]).
    pub fn open(manifest: &Manifest, threads: usize) -> Result<Self, NetworkError> {
        let [(e, ei, eo), (c, ci, co), (f, fi, fo)] = GRAPHS;
        Ok(Self {
            encoder: open(manifest, e, ei, eo, threads)?,
            coarse: open(manifest, c, ci, co, threads)?,
            fine: open(manifest, f, fi, fo, threads)?,
        })
    }

    /// Runs `graph` on `inputs` (in the contract's order) and returns its float32 outputs in
    /// the contract's order; shapes and dtypes are checked against the contract's ranks.
    pub fn run(
        &mut self,
        graph: &str,
        inputs: &[Input<'_>],
    ) -> Result<Vec<F32Tensor>, NetworkError> {
        let (_, in_specs, out_specs) = GRAPHS
            .iter()
            .find(|g| g.0 == graph)
            .ok_or_else(|| NetworkError::Runtime(format!("no graph {graph:?}")))?;
        if in_specs.len() != inputs.len() {
            return Err(NetworkError::Input(format!(
                "{graph}: {} inputs, expected {}",
                inputs.len(),
                in_specs.len()
            )));
        }
        let mut values = Vec::with_capacity(inputs.len());
        for ((name, dtype, rank), input) in in_specs.iter().zip(inputs) {
            let (have_dtype, have_rank) = match input {
                Input::F32(t) => (Dtype::F32, t.shape.len()),
                Input::I64(_) => (Dtype::I64, 2),
                Input::I64Vec(_) => (Dtype::I64, 1),
            };
            if have_dtype != *dtype || have_rank != *rank {
                return Err(NetworkError::Input(format!(
                    "{graph}.{name}: {} of rank {have_rank}, expected {} of rank {rank}",
                    have_dtype.as_str(),
                    dtype.as_str()
                )));
            }
            values.push((*name, to_value(input, name)?));
        }
        let session = match graph {
            "encoder" => &mut self.encoder,
            "coarse" => &mut self.coarse,
            _ => &mut self.fine,
        };
        let outputs = session.run(values).map_err(ort_err(graph))?;
        let mut out = Vec::with_capacity(out_specs.len());
        for (name, _, rank) in out_specs.iter() {
            let value = outputs
                .get(name)
                .ok_or_else(|| NetworkError::Output(format!("{graph}: no output {name}")))?;
            let (shape, data) = value.try_extract_tensor::<f32>().map_err(ort_err(name))?;
            let shape: Vec<usize> = shape
                .iter()
                .map(|&d| usize::try_from(d).unwrap_or(0))
                .collect();
            if shape.len() != *rank || shape.iter().product::<usize>() != data.len() {
                return Err(NetworkError::Output(format!(
                    "{graph}.{name}: shape {shape:?} for {} values, expected rank {rank}",
                    data.len()
                )));
            }
            out.push(F32Tensor {
                shape,
                data: data.to_vec(),
            });
        }
        Ok(out)
    }
}
