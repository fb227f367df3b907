// The embedded CPython is found at run time through an rpath to the libpython that pyo3 linked.
fn main() {
    pyo3_build_config::add_libpython_rpath_link_args();
}
