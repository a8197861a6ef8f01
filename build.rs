//! Generates the protobuf types of `proto/fleetrl.proto` (prost), compiling the file with protox
//! (a protobuf compiler in Rust), so a build needs no `protoc` on the machine.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    println!("cargo:rerun-if-changed=proto/fleetrl.proto");
    let descriptors = protox::compile(["fleetrl.proto"], ["proto"])?;
    prost_build::Config::new().compile_fds(descriptors)?;
    Ok(())
}
