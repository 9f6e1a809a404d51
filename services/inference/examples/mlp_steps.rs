//! A fixed mlp workload: the Agile-PF encoder and actor (the reference models in `fixtures/`),
//! each run `STEPS` times on the kernel named, one policy step being one run of each. It does
//! nothing else after loading, so counting the instructions of runs with two step counts and
//! dividing the difference gives the instructions per policy step: the measure that holds
//! under emulation (`tools/scripts/count_insns.sh`), where time does not.
//!
//! `cargo run --release -p inference --example mlp_steps -- KERNEL STEPS`
//! (KERNEL: `portable`, `avx2` or `neon`, as `APF_MLP_KERNEL` takes them.)

use inference::backend::{Backend, Kernel, MlpBackend};
use std::path::Path;

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [kernel, steps] = args.as_slice() else {
        eprintln!("usage: mlp_steps KERNEL STEPS");
        std::process::exit(2);
    };
    let kernel = Kernel::available()
        .into_iter()
        .find(|k| k.name() == kernel)
        .unwrap_or_else(|| {
            eprintln!("this CPU has no '{kernel}' kernel");
            std::process::exit(2)
        });
    let steps: u64 = steps.parse().expect("STEPS is a whole number");
    let fixtures = Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures");
    let mut models: Vec<MlpBackend> = ["agile_pf_encoder.onnx", "agile_pf_actor.onnx"]
        .iter()
        .map(|f| MlpBackend::load_with(&fixtures.join(f), kernel).expect("the fixture loads"))
        .collect();
    for m in &mut models {
        for i in 0..m.inputs().len() {
            for (j, v) in m.input_mut(i).iter_mut().enumerate() {
                *v = ((j % 17) as f32 - 8.0) * 0.05;
            }
        }
    }
    let mut sum = 0f32;
    for _ in 0..steps {
        for m in &mut models {
            m.run().expect("a step runs");
            sum += m.output(0)[0];
        }
    }
    println!("{} kernel, {steps} steps, checksum {sum}", kernel.name());
}
