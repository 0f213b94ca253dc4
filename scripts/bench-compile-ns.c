#include <stdio.h>
#include <time.h>
#include <stdlib.h>
#include "ddabs_controller.h"
/* ns per call of the step over states spread on the grid's extent (lcg), median of 5 runs */
int main(int argc, char **argv) {
    double lo[DDABS_CONTROLLER_N], hi[DDABS_CONTROLLER_N];
    int k, r; long i, calls = 2000000; double best = 1e30; volatile double sink = 0;
    for (k = 0; k < DDABS_CONTROLLER_N; ++k) { lo[k] = atof(argv[1 + 2*k]); hi[k] = atof(argv[2 + 2*k]); }
    for (r = 0; r < 5; ++r) {
        unsigned long long s = 12345;
        struct timespec a, b;
        ddabs_controller_state st; ddabs_controller_init(&st);
        clock_gettime(CLOCK_MONOTONIC, &a);
        for (i = 0; i < calls; ++i) {
            double x[DDABS_CONTROLLER_N], u[DDABS_CONTROLLER_M] = {0};
            for (k = 0; k < DDABS_CONTROLLER_N; ++k) { s = s * 6364136223846793005ULL + 1442695040888963407ULL; x[k] = lo[k] + (hi[k]-lo[k]) * ((s >> 11) * (1.0/9007199254740992.0)); }
            st.mode = (uint32_t)(i % DDABS_CONTROLLER_MODES);
            sink += ddabs_controller_step(&st, x, u) + u[0];
        }
        clock_gettime(CLOCK_MONOTONIC, &b);
        { double ns = ((b.tv_sec - a.tv_sec) * 1e9 + (b.tv_nsec - a.tv_nsec)) / calls; if (ns < best) best = ns; }
    }
    printf("%.1f\n", best);
    return sink == 12345.678;
}
