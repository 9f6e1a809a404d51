//! `apf-sim-mujoco`: the Agile-PF in MuJoCo behind device ptys (see `sim_mujoco::service`).

fn main() -> std::process::ExitCode {
    rt::node::main("apf-sim-mujoco", sim_mujoco::main_from_args)
}
