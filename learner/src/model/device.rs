//! Compute-device selection: `--device cpu|cuda|cuda:N|auto` parsed into a [`tch::Device`].
//!
//! tch links `-ltorch`, which on a CPU libtorch (and with `--as-needed` linking on a full one)
//! does not pull in `libtorch_cuda.so`; without it `tch::Cuda::is_available()` is false even on a
//! GPU machine. So when CUDA is asked for (or `auto` probes for it) we `dlopen` the CUDA library
//! once, globally, before the first CUDA query. The library must be on the loader's search path
//! (e.g. that machine's `torch/lib` on `LD_LIBRARY_PATH`). CPU always works.

use crate::error::{LearnerError, Result};
use std::fmt;
use std::str::FromStr;
use std::sync::OnceLock;

/// What the user asked for; in configs as its [`fmt::Display`] form.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(try_from = "String", into = "String")]
pub enum DeviceChoice {
    /// The CPU.
    Cpu,
    /// A CUDA device by ordinal; an error if it is not usable.
    Cuda(usize),
    /// CUDA device 0 when available, else the CPU.
    #[default]
    Auto,
}

impl TryFrom<String> for DeviceChoice {
    type Error = LearnerError;
    fn try_from(s: String) -> Result<Self> {
        s.parse()
    }
}

impl From<DeviceChoice> for String {
    fn from(d: DeviceChoice) -> String {
        d.to_string()
    }
}

impl FromStr for DeviceChoice {
    type Err = LearnerError;
    fn from_str(s: &str) -> Result<Self> {
        let s = s.trim().to_ascii_lowercase();
        match s.as_str() {
            "cpu" => Ok(Self::Cpu),
            "cuda" | "gpu" => Ok(Self::Cuda(0)),
            "auto" => Ok(Self::Auto),
            other => match other.strip_prefix("cuda:") {
                Some(n) => n
                    .parse()
                    .map(Self::Cuda)
                    .map_err(|_| LearnerError::Device(format!("bad CUDA ordinal in {other:?}"))),
                None => Err(LearnerError::Device(format!(
                    "unknown device {other:?} (expected cpu, cuda, cuda:N or auto)"
                ))),
            },
        }
    }
}

impl fmt::Display for DeviceChoice {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Cpu => f.write_str("cpu"),
            Self::Cuda(0) => f.write_str("cuda"),
            Self::Cuda(n) => write!(f, "cuda:{n}"),
            Self::Auto => f.write_str("auto"),
        }
    }
}

static CUDA_LOADED: OnceLock<std::result::Result<(), String>> = OnceLock::new();

/// Loads `libtorch_cuda.so` into the process (once; later calls return the first outcome).
pub fn load_cuda_library() -> std::result::Result<(), String> {
    CUDA_LOADED
        .get_or_init(|| {
            let mut errors = Vec::new();
            for name in ["libtorch_cuda.so", "libtorch_cuda_cu.so"] {
                let cname = match std::ffi::CString::new(name) {
                    Ok(c) => c,
                    Err(e) => return Err(e.to_string()),
                };
                // SAFETY: dlopen with a valid NUL-terminated name; the handle is deliberately
                // leaked so the library stays loaded for the life of the process.
                let handle =
                    unsafe { libc::dlopen(cname.as_ptr(), libc::RTLD_NOW | libc::RTLD_GLOBAL) };
                if !handle.is_null() {
                    tracing::info!("loaded {name} for CUDA");
                    return Ok(());
                }
                // SAFETY: dlerror returns a thread-local C string or null.
                let err = unsafe { libc::dlerror() };
                let msg = if err.is_null() {
                    "unknown dlopen error".to_string()
                } else {
                    // SAFETY: non-null dlerror result is a valid C string.
                    unsafe { std::ffi::CStr::from_ptr(err) }
                        .to_string_lossy()
                        .into_owned()
                };
                errors.push(format!("{name}: {msg}"));
            }
            Err(errors.join("; "))
        })
        .clone()
}

/// Resolves a choice into a usable device.
pub fn resolve(choice: DeviceChoice) -> Result<tch::Device> {
    match choice {
        DeviceChoice::Cpu => Ok(tch::Device::Cpu),
        DeviceChoice::Cuda(n) => {
            if let Err(e) = load_cuda_library() {
                return Err(LearnerError::Device(format!(
                    "CUDA requested but libtorch_cuda could not be loaded ({e}); put the CUDA \
                     torch/lib folder on LD_LIBRARY_PATH or use --device cpu"
                )));
            }
            if !tch::Cuda::is_available() {
                return Err(LearnerError::Device(
                    "CUDA requested but no CUDA device is available".into(),
                ));
            }
            let count = tch::Cuda::device_count() as usize;
            if n >= count {
                return Err(LearnerError::Device(format!(
                    "cuda:{n} requested but only {count} CUDA device(s) exist"
                )));
            }
            Ok(tch::Device::Cuda(n))
        }
        DeviceChoice::Auto => {
            if load_cuda_library().is_ok() && tch::Cuda::is_available() {
                Ok(tch::Device::Cuda(0))
            } else {
                Ok(tch::Device::Cpu)
            }
        }
    }
}

/// Parses and resolves a `--device` string in one go.
pub fn parse_device(s: &str) -> Result<tch::Device> {
    resolve(s.parse()?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parse_choices() {
        assert_eq!("cpu".parse::<DeviceChoice>().unwrap(), DeviceChoice::Cpu);
        assert_eq!(
            "CUDA".parse::<DeviceChoice>().unwrap(),
            DeviceChoice::Cuda(0)
        );
        assert_eq!(
            "cuda:1".parse::<DeviceChoice>().unwrap(),
            DeviceChoice::Cuda(1)
        );
        assert_eq!("auto".parse::<DeviceChoice>().unwrap(), DeviceChoice::Auto);
        assert!("tpu".parse::<DeviceChoice>().is_err());
        assert!("cuda:x".parse::<DeviceChoice>().is_err());
        for s in ["cpu", "cuda", "cuda:2", "auto"] {
            assert_eq!(s.parse::<DeviceChoice>().unwrap().to_string(), s);
        }
    }

    #[test]
    fn cpu_and_auto_work() {
        assert_eq!(parse_device("cpu").unwrap(), tch::Device::Cpu);
        let auto = parse_device("auto").unwrap();
        // Whatever auto picks must be usable.
        let t = tch::Tensor::ones([2], (tch::Kind::Float, auto));
        assert_eq!(t.sum(tch::Kind::Float).double_value(&[]), 2.0);
        if !tch::Cuda::is_available() {
            assert_eq!(auto, tch::Device::Cpu);
            assert!(parse_device("cuda").is_err());
        }
    }
}
