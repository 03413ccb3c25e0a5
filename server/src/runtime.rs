//! ONNX Runtime: loading the shared library (ORT 1.31, `ort` load-dynamic) and building sessions on
//! the chosen execution provider.
//!
//! The library is found, in order, at `--ort-lib` / `ort_lib` in the config, `ORT_DYLIB_PATH`, or the
//! repository's `.cache/onnxruntime-1.31.1/` where `make ort` unpacks the official wheel. CUDA and
//! TensorRT are registered with `error_on_failure`, so a machine that cannot run them refuses to start
//! instead of silently running on the CPU.

use std::path::{Path, PathBuf};
use std::sync::{Mutex, OnceLock, PoisonError};

use ort::environment::Environment;
use ort::ep::{self, ExecutionProviderDispatch};
use ort::session::Session;
use ort::session::builder::GraphOptimizationLevel;

/// Environment variable naming the ONNX Runtime library.
pub const ORT_DYLIB_ENV: &str = "ORT_DYLIB_PATH";
/// ONNX Runtime version the server is built and tested against.
pub const ORT_VERSION: &str = "1.31.1";
/// Where `make ort` unpacks the library, relative to the repository root.
pub const ORT_REPO_CACHE: &str = ".cache/onnxruntime-1.31.1/libonnxruntime.so.1.31.1";

/// Where inference runs.
#[derive(
    Debug,
    Clone,
    Copy,
    Default,
    PartialEq,
    Eq,
    serde::Serialize,
    serde::Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum Device {
    /// ONNX Runtime's CPU execution provider (the default: every machine has one).
    #[default]
    Cpu,
    /// NVIDIA GPU through the CUDA execution provider (TensorRT first when enabled).
    Cuda,
}

impl std::fmt::Display for Device {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Device::Cpu => "cpu",
            Device::Cuda => "cuda",
        })
    }
}

/// The one line a `cuda_graph` start on the CPU device is refused with.
pub const CUDA_GRAPH_CPU_MESSAGE: &str = "--cuda-graph needs --device cuda: CUDA graphs are captured and replayed by the CUDA execution provider, and the CPU device has none";

/// Why ONNX Runtime could not be set up.
#[derive(Debug, thiserror::Error)]
pub enum RuntimeError {
    /// The shared library file does not exist.
    #[error(
        "ONNX Runtime library not found at {0} (from {1}): run `make ort` to fetch ONNX Runtime {ORT_VERSION}, \
         or point --ort-lib / {ORT_DYLIB_ENV} at libonnxruntime.so"
    )]
    LibraryMissing(PathBuf, &'static str),
    /// The library exists but could not be loaded (wrong file, wrong version).
    #[error(
        "cannot load ONNX Runtime from {path}: {source}: run `make ort` to fetch ONNX Runtime {ORT_VERSION}"
    )]
    LibraryLoad {
        /// The file.
        path: PathBuf,
        /// The loader's error.
        #[source]
        source: ort::LoadDynamicError,
    },
    /// An execution provider could not be registered on this machine.
    #[error(
        "{provider} execution provider could not be registered ({source}); refusing to fall back to the CPU"
    )]
    Provider {
        /// `CUDA` or `TensorRT`.
        provider: &'static str,
        /// ONNX Runtime's error.
        #[source]
        source: ort::Error,
    },
    /// A session could not be created from a graph.
    #[error("cannot load {path}: {source}")]
    Session {
        /// The graph file.
        path: PathBuf,
        /// ONNX Runtime's error.
        #[source]
        source: ort::Error,
    },
    /// CUDA graphs were asked of the CPU device.
    #[error("{}", CUDA_GRAPH_CPU_MESSAGE)]
    CudaGraphOnCpu,
    /// Any other ONNX Runtime failure.
    #[error("ONNX Runtime: {0}")]
    Ort(#[source] ort::Error),
}

/// Where to look for the library when nothing names it: the repository's cache.
pub fn default_library_path() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("..")
        .join(ORT_REPO_CACHE)
}

/// The library path to use and where the choice came from.
pub fn resolve_library_path(explicit: Option<&Path>) -> (PathBuf, &'static str) {
    if let Some(p) = explicit {
        return (p.to_path_buf(), "--ort-lib");
    }
    match std::env::var_os(ORT_DYLIB_ENV) {
        Some(p) if !p.is_empty() => (PathBuf::from(p), ORT_DYLIB_ENV),
        _ => (default_library_path(), "the repository cache"),
    }
}

/// Session options shared by every worker.
#[derive(Debug, Clone)]
pub struct SessionOptions {
    /// Execution provider.
    pub device: Device,
    /// With `Device::Cuda`: try TensorRT first (CUDA still runs what TensorRT does not take).
    pub tensorrt: bool,
    /// GPU ordinal for CUDA and TensorRT.
    pub device_id: i32,
    /// Intra-op threads per session (CPU).
    pub intra_threads: usize,
    /// Which of the package's layouts the workers run.
    pub layout: crate::package::layouts::LayoutChoice,
    /// Bind the graphs' inputs and outputs (`crate::engine::binding`): the encoder's conditions stay
    /// on the device and go to the denoising graph once per chunk instead of once per step.
    pub io_binding: bool,
    /// Capture the unrolled graph as CUDA graphs (`cuda_graph` in the config, checked there).
    pub cuda_graph: bool,
    /// Scale of the sampler's initial noise (`noise_scale` in the config, in [0, 1]).
    pub noise_scale: f32,
}

/// A loaded ONNX Runtime.
#[derive(Debug, Clone)]
pub struct OrtRuntime {
    env: Environment,
    /// Path of the loaded library.
    pub library: PathBuf,
}

impl OrtRuntime {
    /// Loads the library (see the module docs for the search order) and creates the environment.
    pub fn init(explicit: Option<&Path>) -> Result<Self, RuntimeError> {
        let (library, source) = resolve_library_path(explicit);
        if !library.is_file() {
            return Err(RuntimeError::LibraryMissing(library, source));
        }
        // ONNX Runtime allows one environment per process: the first call creates it, later calls
        // share it (whatever library they name, the first one stays loaded).
        static RUNTIME: OnceLock<OrtRuntime> = OnceLock::new();
        static INIT: Mutex<()> = Mutex::new(());
        let _init = INIT.lock().unwrap_or_else(PoisonError::into_inner);
        if let Some(rt) = RUNTIME.get() {
            return Ok(rt.clone());
        }
        let builder = ort::init_from(&library).map_err(|source| RuntimeError::LibraryLoad {
            path: library.clone(),
            source,
        })?;
        let env = builder
            .with_name("abp-server")
            .build()
            .map_err(RuntimeError::Ort)?;
        Ok(RUNTIME.get_or_init(|| OrtRuntime { env, library }).clone())
    }

    /// Builds one session for `graph` on the chosen execution provider (CUDA graphs enabled in the
    /// CUDA provider when `opts.cuda_graph`: the engine asks it for `sample.onnx` alone).
    pub fn session(&self, graph: &Path, opts: &SessionOptions) -> Result<Session, RuntimeError> {
        if opts.cuda_graph && opts.device == Device::Cpu {
            return Err(RuntimeError::CudaGraphOnCpu);
        }
        let mut builder = Session::builder(&self.env)
            .map_err(RuntimeError::Ort)?
            .with_optimization_level(GraphOptimizationLevel::Level3)
            .map_err(|e| RuntimeError::Ort(e.into()))?
            .with_intra_threads(opts.intra_threads.max(1))
            .map_err(|e| RuntimeError::Ort(e.into()))?;
        for (provider, dispatch) in providers(opts) {
            builder = builder.with_execution_providers([dispatch]).map_err(|e| {
                RuntimeError::Provider {
                    provider,
                    source: e.into(),
                }
            })?;
        }
        builder
            .commit_from_file(graph)
            .map_err(|source| RuntimeError::Session {
                path: graph.to_path_buf(),
                source,
            })
    }
}

/// Execution providers to register, in priority order, each failing loudly.
fn providers(opts: &SessionOptions) -> Vec<(&'static str, ExecutionProviderDispatch)> {
    match opts.device {
        Device::Cpu => Vec::new(),
        Device::Cuda => {
            let mut list = Vec::new();
            if opts.tensorrt {
                list.push((
                    "TensorRT",
                    ep::TensorRT::default()
                        .with_device_id(opts.device_id)
                        .build()
                        .error_on_failure(),
                ));
            }
            list.push((
                "CUDA",
                ep::CUDA::default()
                    .with_device_id(opts.device_id)
                    .with_cuda_graph(opts.cuda_graph)
                    .build()
                    .error_on_failure(),
            ));
            list
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {

    use super::*;

    /// The runtime for unit tests: `ORT_DYLIB_PATH` or the repository cache.
    pub(crate) fn runtime() -> OrtRuntime {
        OrtRuntime::init(None).expect("ONNX Runtime for tests: run `make ort`")
    }

    /// One-thread CPU sessions of the default layout: what the engine's unit tests run.
    pub(crate) fn cpu_options() -> SessionOptions {
        opts(Device::Cpu, false)
    }

    fn opts(device: Device, tensorrt: bool) -> SessionOptions {
        SessionOptions {
            device,
            tensorrt,
            device_id: 0,
            intra_threads: 1,
            layout: Default::default(),
            io_binding: true,
            cuda_graph: false,
            noise_scale: 1.0,
        }
    }

    #[test]
    fn missing_library_is_one_clear_error() {
        let err = OrtRuntime::init(Some(Path::new("/nonexistent/libonnxruntime.so"))).unwrap_err();
        let msg = err.to_string();
        assert!(
            msg.starts_with(
                "ONNX Runtime library not found at /nonexistent/libonnxruntime.so (from --ort-lib)"
            ),
            "{msg}"
        );
        assert!(msg.contains("run `make ort`"), "{msg}");
        assert!(!msg.contains('\n'));
    }

    #[test]
    fn explicit_path_wins_over_everything() {
        let (p, src) = resolve_library_path(Some(Path::new("/x/lib.so")));
        assert_eq!((p, src), (PathBuf::from("/x/lib.so"), "--ort-lib"));
    }

    #[test]
    fn cpu_session_loads_the_oracle() {
        let rt = runtime();
        let dir = crate::package::tests::oracle_dir();
        let s = rt
            .session(&dir.join("velocity.onnx"), &opts(Device::Cpu, false))
            .unwrap();
        let names: Vec<&str> = s.inputs().iter().map(|o| o.name()).collect();
        assert_eq!(names, vec!["x", "t", "target"]);
    }

    #[test]
    fn cuda_on_a_cpu_only_runtime_fails_loudly() {
        // The repository's library is the CPU build: asking for CUDA must refuse, not fall back.
        let rt = runtime();
        let dir = crate::package::tests::oracle_dir();
        for tensorrt in [false, true] {
            let err = rt
                .session(&dir.join("velocity.onnx"), &opts(Device::Cuda, tensorrt))
                .unwrap_err();
            let want = if tensorrt { "TensorRT" } else { "CUDA" };
            assert!(
                matches!(err, RuntimeError::Provider { provider, .. } if provider == want),
                "{err}"
            );
            assert!(err.to_string().contains("refusing to fall back to the CPU"));
        }
    }
}
