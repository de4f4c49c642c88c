"""The VM's speed over time in one idle process: 512^3 bfloat16 matmul GFLOP/s (2 s) / thousands of Mish calls per s (1 s), repeated.
    python docs/results/vm_speed_trace_stop31.py THREADS SECONDS"""
import time, torch, sys
torch.set_num_threads(int(sys.argv[1]) if len(sys.argv)>1 else 2)
a=torch.randn(512,512,dtype=torch.bfloat16); b=torch.randn(512,512,dtype=torch.bfloat16)
x=torch.randn(256,512)
out=[]
t_end=time.time()+float(sys.argv[2]) if len(sys.argv)>2 else time.time()+40
while time.time()<t_end:
    t=time.perf_counter(); n=0
    while time.perf_counter()-t<2:
        for _ in range(50): a@b
        n+=50
    g=2*512**3*n/(time.perf_counter()-t)/1e9
    t=time.perf_counter(); m=0
    while time.perf_counter()-t<1:
        for _ in range(200): torch.nn.functional.mish(x)
        m+=200
    out.append(f"{g:.0f}/{m/(time.perf_counter()-t)/1000:.1f}k")
print(" ".join(out))
