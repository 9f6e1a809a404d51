//! Cost of one 1 ms robot step (what each `apf-sim` tick spends on physics), against a
//! baseline in the same run: the six actuators stepped alone, without the legs' coupling.
//!
//! `cargo run -p sim --example step_cost [--release]`; prints p50/p99/p99.9/max in µs.

use std::time::Instant;

use sim::config::SimConfig;
use sim::joint::{ActuatorCommand, Joint, JointState};
use sim::robot::Robot;

fn report(name: &str, mut ns: Vec<u64>) {
    ns.sort_unstable();
    let p = |q: f64| ns[((ns.len() as f64 - 1.0) * q) as usize] as f64 / 1000.0;
    println!(
        "{name:<28} p50 {:7.1} µs  p99 {:7.1} µs  p99.9 {:7.1} µs  max {:7.1} µs  (n = {})",
        p(0.5),
        p(0.99),
        p(0.999),
        p(1.0),
        ns.len()
    );
}

fn main() {
    let config = SimConfig::shipped();
    let n = 5000;
    let cmd = |k: usize| {
        let q = 0.4 * (k as f64 * 0.006).sin() + 0.5;
        [ActuatorCommand::pd(q, 40.0, 1.5); 6]
    };
    let mut robot = Robot::new(config.robot()).unwrap();
    let mut coupled = Vec::with_capacity(n);
    for k in 0..n {
        let c = cmd(k);
        let t = Instant::now();
        robot.step(0.001, &c);
        coupled.push(t.elapsed().as_nanos() as u64);
    }
    let mut joints: Vec<Joint> = (0..6)
        .map(|_| Joint::new(config.actuator, JointState::at(0.0)).unwrap())
        .collect();
    let mut alone = Vec::with_capacity(n);
    for k in 0..n {
        let c = cmd(k);
        let t = Instant::now();
        for (j, c) in joints.iter_mut().zip(&c) {
            j.step(0.001, c);
        }
        alone.push(t.elapsed().as_nanos() as u64);
    }
    println!(
        "1 ms of physics at {} Hz substeps, {} coupling iterations; {} cores available",
        config.physics.rate_hz,
        config.physics.coupling_iterations,
        std::thread::available_parallelism().map_or(0, |n| n.get())
    );
    report("baseline: 6 actuators alone", alone);
    report("robot (legs coupled)", coupled);
}
