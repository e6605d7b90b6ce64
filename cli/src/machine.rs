//! What a benchmark ran on, printed above every `bench` table: the same binary gave 0.43 of
//! the matrix-product rate in training and 700 closed-loop steps/s on a 2-core EPYC with AVX2,
//! and 0.72 and 1,200–1,650 on a 2-core EPYC with AVX-512, where oneDNN picks other kernels.
//! Figures without the machine beside them get compared as if they came from one.

/// Vector extensions that change which kernels libtorch (oneDNN) and the renderer run, widest
/// last; only those present are named.
const EXTENSIONS: &[(&str, &str)] = &[
    ("avx2", "AVX2"),
    ("fma", "FMA"),
    ("avx512f", "AVX-512F"),
    ("avx512_vnni", "VNNI"),
    ("avx512_bf16", "BF16"),
    ("amx_tile", "AMX"),
];

/// One line: CPU model (with its family and model numbers, which tell CPU generations apart
/// where the model name does not), logical cores, and the extensions present.
pub fn describe() -> String {
    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    match std::fs::read_to_string("/proc/cpuinfo") {
        Ok(text) => from_cpuinfo(&text, cores),
        Err(_) => format!("machine: {cores} logical cores (no /proc/cpuinfo)"),
    }
}

fn from_cpuinfo(text: &str, cores: usize) -> String {
    // The first processor's fields: every core of these machines is alike.
    let field = |name: &str| {
        text.lines()
            .filter_map(|l| l.split_once(':'))
            .find(|(k, _)| k.trim() == name)
            .map(|(_, v)| v.trim().to_string())
    };
    let model = field("model name").unwrap_or_else(|| "unknown CPU".into());
    let generation = match (field("cpu family"), field("model")) {
        (Some(f), Some(m)) => format!(" (family {f}, model {m})"),
        _ => String::new(),
    };
    let flags = field("flags").unwrap_or_default();
    let present: Vec<&str> = EXTENSIONS
        .iter()
        .filter(|(flag, _)| flags.split_whitespace().any(|f| f == *flag))
        .map(|(_, name)| *name)
        .collect();
    let ext = if present.is_empty() {
        "no AVX2".to_string()
    } else {
        present.join(", ")
    };
    format!("machine: {model}{generation}, {cores} logical cores, {ext}")
}

#[cfg(test)]
mod tests {
    use super::*;

    const ZEN4: &str =
        "processor\t: 0\nvendor_id\t: AuthenticAMD\ncpu family\t: 25\nmodel\t\t: 17\n\
        model name\t: AMD EPYC 9R14\nflags\t\t: fpu sse2 avx fma avx2 avx512f avx512bw avx512_vnni \
        avx512_bf16\n\nprocessor\t: 1\nmodel name\t: something else\n";

    #[test]
    fn names_the_first_cpu_and_its_extensions() {
        assert_eq!(
            from_cpuinfo(ZEN4, 2),
            "machine: AMD EPYC 9R14 (family 25, model 17), 2 logical cores, AVX2, FMA, \
             AVX-512F, VNNI, BF16"
        );
    }

    #[test]
    fn a_cpu_without_avx2_says_so() {
        let text = "model name\t: Old\nflags\t\t: fpu sse2 avx\n";
        assert_eq!(
            from_cpuinfo(text, 4),
            "machine: Old, 4 logical cores, no AVX2"
        );
    }

    #[test]
    fn a_flag_is_matched_whole() {
        // `avx512fp16` is not `avx512f`.
        let text = "model name\t: X\nflags\t\t: avx2 avx512fp16\n";
        assert_eq!(from_cpuinfo(text, 1), "machine: X, 1 logical cores, AVX2");
    }
}
