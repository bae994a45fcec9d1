//! Large per-frame images (the input JPEGs, the disparity, error and depth maps) gathered into
//! chunks by the logging thread itself, written in place and sent without a copy.
//!
//! Through `RecordingStream::log`, every image is its own allocation, which Rerun's batcher
//! copies into one chunk per entity each batch (and copies again to trim it); here the map
//! kernels write each frame's row straight into the end of the entity's batch (the JPEG
//! encoder appends its file to it), and the batch's buffer becomes the chunk's buffer. Each row also carries the image's small components
//! (format, meter, colour map and range) in the same chunk: Rerun's image views join an
//! image's components by row, so a buffer whose format came in another row is not drawn.

use std::sync::Arc;

use rerun::external::arrow::array::{Array, ArrayRef, ListArray, UInt8Array};
use rerun::external::arrow::buffer::{Buffer, OffsetBuffer, ScalarBuffer};
use rerun::external::arrow::datatypes::{ArrowNativeType, DataType, Field};
use rerun::external::nohash_hasher::IntMap;
use rerun::log::{Chunk, ChunkComponents, ChunkId, RowId, TimeColumn};
use rerun::{ComponentDescriptor, EntityPath, TimePoint, Timeline, TimelineName};

/// Why a batch could not become a chunk.
#[derive(Debug, thiserror::Error)]
pub(super) enum BlobBatchError {
    #[error("the component {component} of {entity} is not a list of bytes but {datatype}")]
    NotBytes {
        component: String,
        entity: String,
        datatype: DataType,
    },
    #[error("the batch of {entity} holds more than 2 GiB")]
    TooLarge { entity: String },
    #[error("the batch of {entity} does not make a valid Arrow array")]
    Arrow {
        entity: String,
        #[source]
        source: rerun::external::arrow::error::ArrowError,
    },
    #[error("the batch of {entity} does not make a valid chunk")]
    Chunk {
        entity: String,
        #[source]
        source: rerun::log::ChunkError,
    },
}

/// One entity's rows of a byte-list component (an image buffer) not yet sent: `T` is the
/// pixel type the rows are written in, the chunk sees their bytes.
pub(super) struct BlobBatch<T> {
    entity: EntityPath,
    descriptor: ComponentDescriptor,
    /// The component's datatype: a list of bytes.
    datatype: DataType,
    /// The rows' pixels, one after the other.
    values: Vec<T>,
    /// End of each row in `values`.
    ends: Vec<usize>,
    row_ids: Vec<RowId>,
    times: Vec<TimePoint>,
    /// Each row's small components, in the same order of descriptors for every row.
    fields: Vec<Vec<(ComponentDescriptor, ArrayRef)>>,
    /// A batch is sent before a row would take it past this many bytes.
    max_bytes: usize,
    /// Values of the last batch sent: the next one is allocated for as many.
    last_len: usize,
}

impl<T: ArrowNativeType> BlobBatch<T> {
    /// An empty batch for `descriptor` (a component whose datatype is `datatype`, a list of
    /// bytes) of `entity`, sent before it would exceed `max_bytes`.
    pub(super) fn new(
        entity: &str,
        descriptor: ComponentDescriptor,
        datatype: DataType,
        max_bytes: usize,
    ) -> Self {
        Self {
            entity: EntityPath::parse_forgiving(entity),
            descriptor,
            datatype,
            values: Vec::new(),
            ends: Vec::new(),
            row_ids: Vec::new(),
            times: Vec::new(),
            fields: Vec::new(),
            max_bytes,
            last_len: 0,
        }
    }

    /// Rows waiting to be sent.
    pub(super) fn rows(&self) -> usize {
        self.row_ids.len()
    }

    /// Appends a row of `len` zeroed values at `time`, with the other components of `fields`
    /// (the image's format and the like; its buffer component, if any, is left out), and
    /// returns it to be written. The batch is first sent through `rec` when the row would take
    /// it past its byte limit, or when the row has other timelines or other components than
    /// the batch's rows (a chunk's rows share them).
    ///
    /// Returns the row, and whether sending the earlier rows failed (they are lost then, not
    /// this row).
    pub(super) fn push_row(
        &mut self,
        rec: &rerun::RecordingStream,
        time: TimePoint,
        fields: &dyn rerun::AsComponents,
        len: usize,
    ) -> (&mut [T], Result<(), BlobBatchError>) {
        let fields = self.field_batches(fields);
        let sent = self.make_room(rec, &time, &fields, len);
        let start = self.values.len();
        self.values.resize(start + len, T::default());
        self.end_row(time, fields);
        (&mut self.values[start..], sent)
    }

    /// As [`BlobBatch::push_row`] for a row of a length known only once written: `write`
    /// appends the row's values (about `expected_len`) to the batch's; when it fails, what it
    /// appended is taken off again and no row is added.
    ///
    /// Returns what `write` returned, and whether sending the earlier rows failed.
    pub(super) fn push_row_with<R, E>(
        &mut self,
        rec: &rerun::RecordingStream,
        time: TimePoint,
        fields: &dyn rerun::AsComponents,
        expected_len: usize,
        write: impl FnOnce(&mut Vec<T>) -> Result<R, E>,
    ) -> (Result<R, E>, Result<(), BlobBatchError>) {
        let fields = self.field_batches(fields);
        let sent = self.make_room(rec, &time, &fields, expected_len);
        let start = self.values.len();
        let written = write(&mut self.values);
        match written {
            Ok(_) => self.end_row(time, fields),
            Err(_) => self.values.truncate(start),
        }
        (written, sent)
    }

    /// Sends the batch before a row of about `len` values at `time` with `fields` when it
    /// would not fit, or would not share its timelines and components; makes room for it.
    fn make_room(
        &mut self,
        rec: &rerun::RecordingStream,
        time: &TimePoint,
        fields: &[(ComponentDescriptor, ArrayRef)],
        len: usize,
    ) -> Result<(), BlobBatchError> {
        let mut sent = Ok(());
        let full = (self.values.len() + len) * size_of::<T>() > self.max_bytes;
        let other_timelines = self
            .times
            .first()
            .is_some_and(|first| !first.timeline_names().eq(time.timeline_names()));
        let other_fields = self.fields.first().is_some_and(|first| {
            !first
                .iter()
                .map(|(d, a)| (d, a.data_type()))
                .eq(fields.iter().map(|(d, a)| (d, a.data_type())))
        });
        if self.rows() > 0 && (full || other_timelines || other_fields) {
            sent = self.send(rec);
        }
        let wanted = self.last_len.max(len) + len;
        if self.values.capacity() - self.values.len() < len {
            self.values.reserve(wanted);
        }
        sent
    }

    /// Ends the row whose values were just appended.
    fn end_row(&mut self, time: TimePoint, fields: Vec<(ComponentDescriptor, ArrayRef)>) {
        self.ends.push(self.values.len());
        self.row_ids.push(RowId::new());
        self.times.push(time);
        self.fields.push(fields);
    }

    /// The components of `fields` other than the batch's own.
    fn field_batches(
        &self,
        fields: &dyn rerun::AsComponents,
    ) -> Vec<(ComponentDescriptor, ArrayRef)> {
        fields
            .as_serialized_batches()
            .into_iter()
            .filter(|batch| batch.descriptor != self.descriptor)
            .map(|batch| (batch.descriptor, batch.array))
            .collect()
    }

    /// Sends the waiting rows as one chunk through `rec` (nothing when there are none). The
    /// rows are gone afterwards whether or not they made a chunk.
    pub(super) fn send(&mut self, rec: &rerun::RecordingStream) -> Result<(), BlobBatchError> {
        if self.rows() == 0 {
            return Ok(());
        }
        self.last_len = self.values.len();
        let chunk = self.take_chunk();
        rec.send_chunk(chunk?);
        Ok(())
    }

    fn take_chunk(&mut self) -> Result<Chunk, BlobBatchError> {
        let entity = || self.entity.to_string();
        let values = std::mem::take(&mut self.values);
        let ends = std::mem::take(&mut self.ends);
        let row_ids = std::mem::take(&mut self.row_ids);
        let times = std::mem::take(&mut self.times);
        let fields = std::mem::take(&mut self.fields);

        let DataType::List(byte_field) = &self.datatype else {
            return Err(BlobBatchError::NotBytes {
                component: self.descriptor.component.to_string(),
                entity: entity(),
                datatype: self.datatype.clone(),
            });
        };
        let width = size_of::<T>();
        let byte_len = values.len() * width;
        let byte_ends = std::iter::once(0)
            .chain(ends.iter().map(|&end| end * width))
            .map(i32::try_from)
            .collect::<Result<Vec<i32>, _>>()
            .map_err(|_| BlobBatchError::TooLarge { entity: entity() })?;
        // The pixels' allocation becomes the chunk's byte buffer as it is.
        let bytes = UInt8Array::new(
            ScalarBuffer::new(Buffer::from_vec(values), 0, byte_len),
            None,
        );
        let arrow = |source| BlobBatchError::Arrow {
            entity: entity(),
            source,
        };
        let blobs = ListArray::try_new(
            byte_field.clone(),
            OffsetBuffer::new(ScalarBuffer::from(byte_ends)),
            Arc::new(bytes),
            None,
        )
        .map_err(arrow)?;
        let rows = ListArray::try_new(
            Arc::new(Field::new_list_field(blobs.data_type().clone(), true)),
            OffsetBuffer::from_lengths(std::iter::repeat_n(1, row_ids.len())),
            Arc::new(blobs),
            None,
        )
        .map_err(arrow)?;

        let timelines: IntMap<TimelineName, TimeColumn> = times
            .first()
            .map(|first| {
                first
                    .iter()
                    .map(|(name, cell)| {
                        let column: Vec<i64> = times
                            .iter()
                            .map(|t| t.get(name).map_or(i64::MIN, i64::from))
                            .collect();
                        let timeline = Timeline::new(*name, cell.typ());
                        (
                            *name,
                            TimeColumn::new(None, timeline, ScalarBuffer::from(column)),
                        )
                    })
                    .collect()
            })
            .unwrap_or_default();
        let mut columns = vec![(self.descriptor.clone(), rows)];
        for (i, (descriptor, _)) in fields.first().into_iter().flatten().enumerate() {
            let arrays: Vec<&dyn Array> = fields.iter().map(|row| row[i].1.as_ref()).collect();
            let values = rerun::external::arrow::compute::concat(&arrays).map_err(arrow)?;
            let column = ListArray::try_new(
                Arc::new(Field::new_list_field(values.data_type().clone(), true)),
                OffsetBuffer::from_lengths(arrays.iter().map(|a| a.len())),
                values,
                None,
            )
            .map_err(arrow)?;
            columns.push((descriptor.clone(), column));
        }
        let components: ChunkComponents = columns.into_iter().collect();
        Chunk::from_native_row_ids(
            ChunkId::new(),
            self.entity.clone(),
            None,
            &row_ids,
            timelines,
            components,
        )
        .map_err(|source| BlobBatchError::Chunk {
            entity: entity(),
            source,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rerun::external::arrow::array::AsArray as _;

    /// A recording kept in memory, and its storage.
    fn memory_recording() -> (rerun::RecordingStream, rerun::sink::MemorySinkStorage) {
        rerun::RecordingStreamBuilder::new("blob-batch")
            .memory()
            .unwrap()
    }

    /// The chunks `rec` (a memory recording) sent so far.
    fn sent_chunks(
        rec: &rerun::RecordingStream,
        storage: &rerun::sink::MemorySinkStorage,
    ) -> Vec<Chunk> {
        rec.flush_blocking().unwrap();
        storage
            .take()
            .into_iter()
            .filter_map(|msg| match msg {
                rerun::log::LogMsg::ArrowMsg(_, arrow) => Chunk::from_arrow_msg(&arrow).ok(),
                _ => None,
            })
            .filter(|chunk| chunk.entity_path() == &EntityPath::parse_forgiving("/cam/map"))
            .collect()
    }

    /// Each row's bytes in `chunk`'s depth-image buffer column.
    fn rows_of(chunk: &Chunk) -> Vec<Vec<u8>> {
        let column = chunk
            .components()
            .get(rerun::DepthImage::descriptor_buffer().component)
            .expect("a buffer column");
        let rows = &column.list_array;
        (0..rows.len())
            .map(|i| {
                let blobs = rows.value(i);
                let blob = blobs.as_list::<i32>().value(0);
                blob.as_primitive::<rerun::external::arrow::datatypes::UInt8Type>()
                    .values()
                    .to_vec()
            })
            .collect()
    }

    /// A depth image's small components.
    fn fields() -> rerun::DepthImage {
        rerun::DepthImage::update_fields().with_format(rerun::components::ImageFormat::depth(
            [2, 1],
            rerun::datatypes::ChannelDatatype::U16,
        ))
    }

    fn batch(max_bytes: usize) -> BlobBatch<u16> {
        BlobBatch::new(
            "/cam/map",
            rerun::DepthImage::descriptor_buffer(),
            <rerun::components::ImageBuffer as rerun::Loggable>::arrow_datatype(),
            max_bytes,
        )
    }

    #[test]
    fn rows_become_one_chunk_with_their_bytes_and_times() {
        let (rec, storage) = memory_recording();
        let mut batch = batch(1 << 20);
        for frame in 0..3u16 {
            rec.set_time_sequence("frame", i64::from(frame));
            let (row, sent) = batch.push_row(&rec, rec.now(), &fields(), usize::from(frame) + 1);
            sent.unwrap();
            row.fill(0x0100 + frame);
        }
        assert_eq!(batch.rows(), 3);
        batch.send(&rec).unwrap();
        assert_eq!(batch.rows(), 0);
        batch.send(&rec).unwrap();

        let chunks = sent_chunks(&rec, &storage);
        assert_eq!(chunks.len(), 1, "one chunk, and none for an empty batch");
        let chunk = &chunks[0];
        // Little-endian u16 0x0100 + frame, frame + 1 times.
        assert_eq!(
            rows_of(chunk),
            [vec![0, 1], vec![1, 1, 1, 1], vec![2, 1, 2, 1, 2, 1]]
        );
        // Each row's format, in the same rows as its pixels.
        let formats = chunk
            .components()
            .get(rerun::DepthImage::descriptor_format().component)
            .expect("a format column");
        assert_eq!(formats.list_array.len(), 3);
        assert_eq!(formats.list_array.null_count(), 0);
        let frames = chunk
            .timelines()
            .get(&TimelineName::from("frame"))
            .expect("the frame timeline");
        assert_eq!(frames.times_raw(), [0, 1, 2]);
    }

    #[test]
    fn a_row_written_in_place_is_kept_only_when_writing_succeeds() {
        let (rec, storage) = memory_recording();
        let mut batch = batch(1 << 20);
        rec.set_time_sequence("frame", 0);
        let (written, sent) = batch.push_row_with(&rec, rec.now(), &fields(), 2, |values| {
            values.extend([1u16, 2, 3]);
            Ok::<_, ()>(3)
        });
        assert_eq!((written, sent.is_ok()), (Ok(3), true));
        let (failed, _) = batch.push_row_with(&rec, rec.now(), &fields(), 2, |values| {
            values.push(9);
            Err::<usize, _>("the encoder failed halfway")
        });
        assert!(failed.is_err());
        assert_eq!(batch.rows(), 1, "the failed row is not added");
        batch.send(&rec).unwrap();
        let rows: Vec<Vec<u8>> = sent_chunks(&rec, &storage)
            .iter()
            .flat_map(rows_of)
            .collect();
        assert_eq!(
            rows,
            [vec![1, 0, 2, 0, 3, 0]],
            "and its values are taken off"
        );
    }

    #[test]
    fn a_full_batch_or_other_timelines_send_the_rows_before_the_new_one() {
        let (rec, storage) = memory_recording();
        // Room for two rows of 4 values.
        let mut batch = batch(16);
        rec.set_time_sequence("frame", 0);
        for _ in 0..3 {
            batch.push_row(&rec, rec.now(), &fields(), 4).1.unwrap();
        }
        assert_eq!(batch.rows(), 1, "the third row went to a new batch");
        rec.set_time("capture_time", std::time::Duration::from_secs(1));
        batch.push_row(&rec, rec.now(), &fields(), 1).1.unwrap();
        assert_eq!(
            batch.rows(),
            1,
            "a row with one timeline more went to a new batch"
        );
        batch
            .push_row(&rec, rec.now(), &fields().with_meter(1000.0), 1)
            .1
            .unwrap();
        assert_eq!(
            batch.rows(),
            1,
            "a row with one component more went to a new batch"
        );
        batch.send(&rec).unwrap();

        let sizes: Vec<Vec<usize>> = sent_chunks(&rec, &storage)
            .iter()
            .map(|c| rows_of(c).iter().map(Vec::len).collect())
            .collect();
        assert_eq!(sizes, [vec![8, 8], vec![8], vec![2], vec![2]]);
    }
}
