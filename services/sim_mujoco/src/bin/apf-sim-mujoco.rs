//! `apf-sim-mujoco`: the Agile-PF in MuJoCo behind device ptys (see `sim_mujoco::service`).

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
    sim_mujoco::main_from_args(std::env::args().collect())
}
