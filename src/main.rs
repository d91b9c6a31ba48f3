fn main() -> std::process::ExitCode {
    portalfarm::cli::main()
}
