//! `xslider bench sinkhorn` without the binary: the same cases, printed as JSON, for profiling
//! the Sinkhorn module alone (`cargo build --workspace --locked --example sinkhorn_speed`, then
//! `target/debug/examples/sinkhorn_speed WARMUP ITERS`).
fn main() {
    let args: Vec<usize> = std::env::args()
        .skip(1)
        .map(|a| a.parse().expect("warmup and iters are counts"))
        .collect();
    let (warmup, iters) = (
        args.first().copied().unwrap_or(1),
        args.get(1).copied().unwrap_or(5),
    );
    let bench = xslider_models::bench::sinkhorn(512, 66, 0.1, 100, warmup, iters);
    println!(
        "{}",
        serde_json::to_string_pretty(&bench).expect("serialisable")
    );
}
