//! Compiles FMI 2's variadic logger callback (src/fmu/logger2.c): Rust cannot define a variadic
//! function, and a few lines of C format an FMU's printf-style log messages with their arguments.

fn main() {
    println!("cargo:rerun-if-changed=src/fmu/logger2.c");
    cc::Build::new()
        .file("src/fmu/logger2.c")
        .warnings(true)
        .compile("ddabs_fmi2_logger");
}
