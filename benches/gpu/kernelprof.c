// Kernel-level GPU profile for the GPU bench (issue 9: "report the profile"). A CUPTI injection
// library: the CUDA driver loads it when CUDA_INJECTION64_PATH names it and calls
// InitializeInjection, which turns on CUPTI's activity records for kernels (graph replays
// included: each replayed node is its own record) and copies/memsets. Every record is written
// as one CSV line to $KPROF_OUT (default /tmp/kprof.csv):
//   kernel,<start ns>,<end ns>,<graph id>,<stream id>,<grid x·y·z>,<block x·y·z>,<name>
//   copy,<start ns>,<end ns>,<graph id>,<stream id>,<bytes>,<kind: 1 HtoD 2 DtoH 8 DtoD…>,memcpy
//   memset,<start ns>,<end ns>,<graph id>,<stream id>,<bytes>,0,memset
// benches/gpu/kprof.py turns the file into per-kernel totals and per-phase busy/idle time.
//
//   gcc -O2 -shared -fPIC -I$CUPTI/include -o libkernelprof.so kernelprof.c
//     $CUPTI/lib/libcupti.so.13 -Wl,-rpath,'$ORIGIN'
#include <cupti.h>
#include <stdio.h>
#include <stdlib.h>

static FILE *out;

static void CUPTIAPI buffer_requested(uint8_t **buffer, size_t *size, size_t *max_records) {
  *size = 8u << 20;
  *buffer = (uint8_t *)aligned_alloc(8, *size);
  *max_records = 0;
}

static void CUPTIAPI buffer_completed(CUcontext ctx, uint32_t stream, uint8_t *buffer, size_t size, size_t valid) {
  (void)ctx;
  (void)stream;
  (void)size;
  CUpti_Activity *rec = NULL;
  while (cuptiActivityGetNextRecord(buffer, valid, &rec) == CUPTI_SUCCESS) {
    switch (rec->kind) {
      case CUPTI_ACTIVITY_KIND_KERNEL:
      case CUPTI_ACTIVITY_KIND_CONCURRENT_KERNEL: {
        const CUpti_ActivityKernel10 *k = (const CUpti_ActivityKernel10 *)rec;
        fprintf(out, "kernel,%llu,%llu,%u,%u,%d,%d,%s\n", (unsigned long long)k->start, (unsigned long long)k->end,
                k->graphId, k->streamId, k->gridX * k->gridY * k->gridZ, k->blockX * k->blockY * k->blockZ,
                k->name ? k->name : "?");
        break;
      }
      case CUPTI_ACTIVITY_KIND_MEMCPY: {
        const CUpti_ActivityMemcpy6 *m = (const CUpti_ActivityMemcpy6 *)rec;
        fprintf(out, "copy,%llu,%llu,%u,%u,%llu,%u,memcpy\n", (unsigned long long)m->start,
                (unsigned long long)m->end, m->graphId, m->streamId, (unsigned long long)m->bytes, m->copyKind);
        break;
      }
      case CUPTI_ACTIVITY_KIND_MEMSET: {
        const CUpti_ActivityMemset4 *m = (const CUpti_ActivityMemset4 *)rec;
        fprintf(out, "memset,%llu,%llu,%u,%u,%llu,0,memset\n", (unsigned long long)m->start,
                (unsigned long long)m->end, m->graphId, m->streamId, (unsigned long long)m->bytes);
        break;
      }
      default:
        break;
    }
  }
  size_t dropped = 0;
  if (cuptiActivityGetNumDroppedRecords(ctx, stream, &dropped) == CUPTI_SUCCESS && dropped)
    fprintf(out, "dropped,%zu,0,0,0,0,0,records\n", dropped);
  free(buffer);
}

static void flush_at_exit(void) {
  cuptiActivityFlushAll(CUPTI_ACTIVITY_FLAG_FLUSH_FORCED);
  if (out) fflush(out);
}

int InitializeInjection(void) {
  const char *path = getenv("KPROF_OUT");
  out = fopen(path && *path ? path : "/tmp/kprof.csv", "w");
  if (!out) return 0;
  setvbuf(out, NULL, _IOFBF, 1u << 20);
  if (cuptiActivityRegisterCallbacks(buffer_requested, buffer_completed) != CUPTI_SUCCESS) return 0;
  cuptiActivityEnable(CUPTI_ACTIVITY_KIND_CONCURRENT_KERNEL);
  cuptiActivityEnable(CUPTI_ACTIVITY_KIND_MEMCPY);
  cuptiActivityEnable(CUPTI_ACTIVITY_KIND_MEMSET);
  atexit(flush_at_exit);
  return 1;
}
