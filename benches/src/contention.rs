//! How contended the machine was while a result was measured, as this crate's benchmarks
//! print and store it: [`rt::host`]'s helpers under the names the benches use.

pub use rt::host::{
    CELL_HEADERS as HEADERS, CONTENDED_NOTE, any_contended, contention_cells as cells,
    contention_line as line, finish_meter as finish, start_meter as start,
};
