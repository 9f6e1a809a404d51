//! The serial latency benchmark, run briefly so it keeps working: every frame is accounted
//! for on both paths and the report prints. Asserts nothing about speed.

#[path = "../benches/serial_latency.rs"]
#[allow(dead_code)]
mod bench;

#[test]
fn the_serial_latency_bench_runs_and_accounts_for_every_frame() {
    let opts = bench::Options {
        frames: 100,
        cpu: None,
        priority: None,
    };
    let r = bench::run(&opts, env!("CARGO_BIN_EXE_apf-sensing"));
    assert_eq!(r.missing, 0);
    for h in [&r.pty_baseline, &r.arrival, &r.published, &r.received] {
        assert_eq!(h.len(), 100);
    }
    // Each later stamp is taken after the earlier one, so the distributions are ordered.
    assert!(r.arrival.min() <= r.published.min());
    assert!(r.published.max() <= r.received.max());
    // Both paths carry their contention figures (whether the machine was quiet is not judged).
    for c in [&r.baseline_contention, &r.sensing_contention] {
        let c = c.expect("contention figures (/proc/stat readable)");
        assert!(c.steal_pct >= 0.0 && c.outside_cpu_pct >= 0.0, "{c:?}");
        assert!(c.window_s > 0.0, "{c:?}");
    }
    let text = bench::report(&opts, &r);
    assert!(
        text.contains("p99.9") && text.contains("baseline"),
        "{text}"
    );
    assert!(
        text.contains("contention (baseline): steal ")
            && text.contains("contention (sensing path): steal "),
        "{text}"
    );
    println!("{text}");
}
